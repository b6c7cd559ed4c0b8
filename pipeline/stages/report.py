"""`lada tables` (the paper's tables and figures from reports/metrics), `lada serve` (the Prefect
deployments ``ablations/ablations`` and ``repro/repro`` on a local Prefect server) and `lada repro`
(the DAG's stale stages, several at once, under one MLflow parent run: :mod:`pipeline.scheduler`;
``--jobs 1``: `dvc repro` itself; ``--profile``: a profile's `dvc exp run`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer


def tables(
    metrics_dir: Path = typer.Option(Path("reports/metrics"), help="eval summaries (*.json with a 'benchmark' key)"),
    curves_dir: Path = typer.Option(Path("reports/curves"), help="step-wise training curves, <stage>@<item>.csv"),
    out: Path = typer.Option(Path("reports"), help="writes <out>/tables/*.{md,tex} and <out>/figures/*.png"),
    variants: Optional[list[str]] = typer.Option(None, help="variant rows, in order (default: params 'variants')"),
) -> None:
    """Tables 1-3 (Markdown + LaTeX, our measured rows beside the paper's reported rows) and the figures.

    In a DVC project only the summaries and curves that a stage of dvc.yaml writes are read: a file
    under the project that no stage declares (a git-tracked report of a stage another profile runs
    and this one does not, e.g. the default's ``eval_libero@no_scl.json`` under the smoke profile)
    is left out and named, so a table never mixes two profiles' measurements."""
    from lada import report as Rp
    from pipeline import tracking
    from pipeline.params import load_params, repo_root

    root = repo_root()
    params = load_params() if (root / "params.yaml").exists() else {}
    vs = tuple(variants or params.get("variants") or Rp.DEFAULT_VARIANTS)
    # Table 2's measured rows: the variants the DAG evaluates on MimicGen (params mimicgen_variants)
    per_table = {"mimicgen": tuple(params["mimicgen_variants"])} if params.get("mimicgen_variants") and not variants else None
    with tracking.stage_run("tables", None, params, keys=[]) as run:
        metrics = Rp.load_metrics(metrics_dir) if metrics_dir.exists() else []
        csvs = sorted(curves_dir.glob("*.csv")) if curves_dir.exists() else []
        written_by_dag = _written_by_stages(root)
        left_out = [Path(m["_file"]) for m in metrics if not written_by_dag(Path(m["_file"]))]
        left_out += [c for c in csvs if not written_by_dag(c)]
        metrics = [m for m in metrics if written_by_dag(Path(m["_file"]))]
        csvs = [c for c in csvs if written_by_dag(c)]
        written = Rp.write_tables(metrics, out, vs, per_table)
        from lada.report_robustness import write_robustness
        written += write_robustness(metrics, out, vs)
        figs = out / "figures"
        from lada.report_generalization import write_generalization
        written += write_generalization(metrics, out)
        written.append(Rp.plot_mimicgen_multitask(metrics, figs / "mimicgen_multitask.png"))
        written.append(_pretraining_table(metrics_dir, out, vs, written_by_dag))
        from lada.report_seeds import plot_seeds   # Tables 1 and 3's rows over their training seeds
        written.append(plot_seeds(Rp.measured_rows(metrics, "libero", Rp.R.LIBERO_SUITES, vs), figs / "libero_seeds.png",
                                  "Table 1 over training seeds (LIBERO, ours, small-scale)"))
        by_stage: dict[str, dict[str, dict]] = {}
        for csv in csvs:
            by_stage.setdefault(csv.stem.split("@")[0], {})[csv.stem] = Rp.read_curve(csv)
        for stage, curves in by_stage.items():
            written.append(Rp.plot_curves(curves, figs / f"curves_{stage}.png", stage=stage))
        for p in written:
            run.log_artifact(p, "tables" if p.suffix in (".md", ".tex") else "figures")
    if left_out:
        typer.echo(f"left out {len(left_out)} file(s) no stage of dvc.yaml writes: " + ", ".join(p.name for p in left_out))
    typer.echo(f"{len(metrics)} summaries -> " + ", ".join(str(p) for p in written))


def _pretraining_table(metrics_dir: Path, out: Path, variants: tuple[str, ...], written_by_dag) -> Path:
    """``<out>/tables/pretraining.md``: the pretraining diagnostics of every run (``pretrain@<run>.json``
    that a stage writes) over each variant's seeds."""
    from lada.fileio import atomic_write
    from lada.report import load_metrics
    from lada.report_seeds import pretraining_markdown
    found = load_metrics(metrics_dir, "pretrain@*.json", key=None) if metrics_dir.exists() else []
    runs = {Path(m["_file"]).stem.split("@", 1)[1]: m for m in found if written_by_dag(Path(m["_file"]))}
    return atomic_write(out / "tables" / "pretraining.md", pretraining_markdown(runs, variants))


def _written_by_stages(root: Path):
    """``path -> bool``: whether a stage of ``<root>/dvc.yaml`` (as DVC resolves it against this
    params.yaml) declares the file as an output. Files outside the project, and every file where
    there is no dvc.yaml, count as written."""
    if not (root / "dvc.yaml").is_file():
        return lambda path: True
    from pipeline.dvcfile import load_stages
    declared = {(root / st.wdir / o.path).resolve() for st in load_stages(root / "dvc.yaml").values() for o in st.outs}
    top = root.resolve()

    def written(path: Path) -> bool:
        p = path.resolve()
        return p in declared or top not in p.parents
    return written


def serve(
    port: int = typer.Option(4200, help="port of the local Prefect server started when none answers"),
    stop: bool = typer.Option(False, "--stop", help="stop what an earlier `lada serve` started, by PID"),
) -> None:
    """Start a local Prefect server (unless $PREFECT_API_URL answers) and a process serving the
    deployments `ablations/ablations` and `repro/repro`; print their PIDs and how to stop them."""
    from pipeline import flows
    from pipeline.params import repo_root

    root = repo_root()
    if stop:
        stopped = flows.stop(root)
        typer.echo(f"stopped {stopped}" if stopped else "nothing recorded as running (.prefect/lada-serve.json)")
        return
    rec = flows.launch(root, port=port)
    pids = [p for p in (rec["serve_pid"], rec["server_pid"]) if p]
    typer.echo(f"Prefect API: {rec['api_url']}  (UI: {rec['api_url'].removesuffix('/api')})")
    if rec["server_pid"]:
        typer.echo(f"Prefect server pid {rec['server_pid']}")
    typer.echo(f"serve process pid {rec['serve_pid']} (deployments ablations/ablations, repro/repro)")
    typer.echo(f"logs: {', '.join(rec['logs'])}")
    typer.echo(f"run:  PREFECT_API_URL={rec['api_url']} prefect deployment run ablations/ablations")
    typer.echo(f"stop: lada serve --stop   (or: kill -- {' '.join(f'-{p}' for p in pids)}; each is a process group)")


def repro(
    targets: Optional[list[str]] = typer.Argument(None, help="stages to reproduce (default: all)"),
    force: bool = typer.Option(False, "--force", help="pass --force to dvc repro / dvc exp run"),
    profile: Optional[str] = typer.Option(
        None, "--profile", help="a profile: params/<name>.yaml (paper, smoke) or a path to an overlay file. "
        "Runs `dvc exp run --set-param ...` with its differences from params.yaml (docs/profiles.md)"),
    workspace: bool = typer.Option(
        False, "--workspace", help="with --profile: run the experiment in this checkout (DVC writes the profile's "
        "values into params.yaml; an interrupted run resumes with the same command) instead of a temporary copy"),
    name: Optional[str] = typer.Option(None, "--name", help="with --profile: the DVC experiment's name "
                                       "(default: <profile>-<UTC date>-<time>)"),
    jobs: int = typer.Option(0, "--jobs", "-j", help="stages run at once (0: one per core this process may use); "
                             "1: plain `dvc repro`. Not with --profile (`dvc exp run` runs one at a time)"),
) -> None:
    """Reproduce the DAG under one MLflow parent run, so every stage run of this repro is grouped (no Prefect
    needed): the stale stages of dvc.yaml, several at once, each `dvc commit`-ed when it ends
    (pipeline.scheduler); with --jobs 1, `dvc repro` itself. With --profile: the profile's experiment,
    `dvc exp run`, under the same parent run."""
    from pipeline.params import repo_root
    if jobs < 0:
        typer.echo(f"lada repro: --jobs must be >= 0, got {jobs}", err=True)
        raise typer.Exit(2)
    if profile is None:
        if workspace or name:
            typer.echo("lada repro: --workspace and --name go with --profile", err=True)
            raise typer.Exit(2)
        from pipeline import scheduler
        from pipeline.dvcfile import repro_under_parent
        try:
            if jobs == 1:
                repro_under_parent(repo_root(), targets, force, capture=False)
            else:
                scheduler.repro(repo_root(), targets, force, jobs or None, echo=lambda line: typer.echo(line))
        except (RuntimeError, KeyError) as e:
            typer.echo(str(e), err=True)
            raise typer.Exit(1) from None
        return
    if jobs > 1:
        typer.echo("lada repro: --jobs goes without --profile (`dvc exp run` runs one stage at a time)", err=True)
        raise typer.Exit(2)
    try:
        plan = profile_experiment(repo_root(), profile, targets, force, workspace, name)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"lada repro: {' '.join(str(e).split())}", err=True)
        raise typer.Exit(2) from None
    try:
        run_profile_experiment(plan)
    except RuntimeError as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(1) from None
    if workspace:
        typer.echo(f"experiment {plan.name!r}: its params, dvc.lock, reports and outputs are in this checkout")
    else:
        typer.echo(f"experiment {plan.name!r} (this checkout is unchanged): `dvc exp show`; `dvc exp apply {plan.name}` "
                   f"brings its params, dvc.lock, reports and outputs here; `dvc exp branch {plan.name} <branch>` keeps it")


@dataclass(frozen=True)
class ProfilePlan:
    """One profile's `dvc exp run`: where it runs, the experiment's name, the overlay (its path in
    the repository), the dvc arguments and the environment."""

    root: Path
    name: str
    profile: str
    args: list[str]
    env: dict[str, str]


def profile_experiment(root: Path, profile: str, targets: Optional[list[str]] = None, force: bool = False,
                       workspace: bool = False, name: Optional[str] = None) -> ProfilePlan:
    """Check the profile against params.yaml and plan its `dvc exp run`: ``--set-param`` overrides
    that turn this checkout's params.yaml into params.yaml + overlay (checked with DVC's own
    override code to write exactly that), ``--temp`` unless ``workspace``. A bad profile raises
    ValueError (unknown name, a key params.yaml lacks, ...). A checkout whose params.yaml already
    is HEAD's with this profile applied (an interrupted ``--workspace`` run) gets no overrides."""
    import datetime as _dt
    import re

    from pipeline import tracking
    from pipeline.dvcfile import tool_env
    from pipeline.params import (OVERLAY_ENV, PARAMS_FILE, PROFILE_ENV, apply_overlay, check_overrides_with_dvc,
                                 profile_applied, profile_path, read_yaml, relative_to_root, set_param_overrides)

    path = profile_path(profile, root)
    rel = relative_to_root(path, root)
    current = read_yaml(root / PARAMS_FILE)
    if not Path(rel).is_absolute() and profile_applied(root, rel):
        target = current
    else:
        target = apply_overlay(current, read_yaml(path), rel)
    overrides = set_param_overrides(current, target)
    check_overrides_with_dvc(root / PARAMS_FILE, overrides, target)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    exp = name or f"{re.sub(r'[^A-Za-z0-9_-]+', '-', path.stem)}-{stamp}"
    args = ["exp", "run", "--name", exp, *([] if workspace else ["--temp"]), *(["--force"] if force else []),
            *[a for o in overrides for a in ("--set-param", o)], *(targets or [])]
    env = tool_env()
    # a --temp run's stages work in .dvc/tmp/exps/<dir>: they find their params.yaml from there
    # (not $LADA_ROOT), and record into this checkout's MLflow store
    env.pop("LADA_ROOT", None)
    env.pop(OVERLAY_ENV, None)               # the profile is in params.yaml: never applied twice
    env.setdefault("MLFLOW_TRACKING_URI", tracking.tracking_uri(root))
    if not Path(rel).is_absolute():
        env[PROFILE_ENV] = rel               # git_info: params.yaml = HEAD's + this overlay is no edit
    return ProfilePlan(root, exp, rel, args, env)


def run_profile_experiment(plan: ProfilePlan) -> None:
    """The planned `dvc exp run` under one MLflow parent run named ``repro`` (tags: profile, experiment)."""
    import shutil
    import subprocess

    from pipeline import tracking
    tags = {"flow": "repro", "profile": plan.profile, "dvc.experiment": plan.name}
    with tracking.parent_run("repro", tags, root=plan.root):
        exe = shutil.which("dvc", path=plan.env["PATH"]) or "dvc"
        env = {**plan.env, **{k: v for k, v in os.environ.items() if k == tracking.PARENT_ENV}}
        rc = subprocess.run([exe, *plan.args], cwd=plan.root, env=env).returncode
        if rc != 0:
            raise RuntimeError(f"`dvc {' '.join(plan.args[:4])} ...` failed in {plan.root} (exit {rc})")


COMMANDS = {"tables": tables, "serve": serve, "repro": repro}
