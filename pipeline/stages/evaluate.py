"""`lada eval`: roll out a fine-tuned checkpoint on LIBERO or MimicGen suites; write the episode
records, the summary, and the DVC metrics JSON that `lada tables` reads (also logged to MLflow).

params.yaml section read: ``eval.<benchmark>`` with optional ``suites``, ``trials`` (init states
per task), ``workers``, ``envs_per_worker`` (envs a worker steps, batching their policy
queries), ``videos_per_task`` and ``protocol`` (overrides of the task protocol; ``protocol.perturb``:
visual perturbations, as ``--perturb``), and the top-level ``profile`` (the row label in the tables,
e.g. "default (small-scale)"). LIBERO-PRO suites (``--suites libero_goal_swap``) run with their base
suite's protocol; see docs/robustness.md.
"""

from __future__ import annotations

import datetime as _dt
import functools
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import typer

BENCHMARKS = ("libero", "mimicgen")
DEFAULT_SUITES = {"libero": ["libero_spatial", "libero_object", "libero_goal", "libero_10"]}


def _suites_for(benchmark: str, suites: list[str] | None, section: dict[str, Any]) -> list[str]:
    """The suites to evaluate: ``--suites``, else params ``eval.<benchmark>.suites``, else the default
    four. LIBERO-PRO suites (``libero_goal_swap``, ...) are LIBERO suites with their base suite's protocol;
    the real-robot twin's (``CubeInBox``, ...) are MimicGen suites, with MimicGen's."""
    from lada.sim.base import LIBERO_PRO_SUITES, LIBERO_SUITES, MIMICGEN_VARIANTS, TWIN_SUITES
    known = (list(LIBERO_SUITES) + list(LIBERO_PRO_SUITES) if benchmark == "libero"
             else list(MIMICGEN_VARIANTS) + list(TWIN_SUITES))
    default = DEFAULT_SUITES.get(benchmark) or list(MIMICGEN_VARIANTS)     # the twin's only when named
    chosen = list(suites or section.get("suites") or default)
    bad = [s for s in chosen if s not in known]
    if bad:
        raise typer.BadParameter(f"suites {bad} are not {benchmark} suites; known: {', '.join(known)}")
    return chosen


def _perturbations(benchmark: str, perturb: list[str] | None, section: dict[str, Any]) -> tuple[str, ...]:
    """The visual perturbations (``--perturb``, else params ``eval.<benchmark>.protocol.perturb``), in
    canonical form, written into ``section['protocol']`` so that every episode's protocol (and with
    it the resume key and the summary) carries them. A bad family or magnitude: one line, exit 2."""
    from lada.sim.perturb import canonical

    proto = dict(section.get("protocol") or {})
    spec = perturb if perturb else proto.get("perturb")
    try:
        chosen = canonical(spec)
    except ValueError as e:
        _fail(f"--perturb: {e}")
    if chosen:
        section["protocol"] = {**proto, "perturb": list(chosen)}
    return chosen


def _default_metrics(benchmark: str, variant: str, suites: list[str], perturb: tuple[str, ...], out: Path) -> Path:
    """``reports/metrics/eval_<benchmark>@<variant>.json``, the one `lada tables` reads a variant's row
    from; a robustness evaluation (a LIBERO-PRO suite or a perturbation) writes ``<out>/metrics.json``
    instead, so it never replaces or doubles that row."""
    from lada.sim.base import LIBERO_PRO_SUITES

    if perturb or set(suites) & set(LIBERO_PRO_SUITES):
        return out / "metrics.json"
    return Path("reports/metrics") / f"eval_{benchmark}@{variant}.json"


def provenance(params: dict[str, Any]) -> dict[str, Any]:
    """What every measured table row carries: profile, commit, dirty flag and date."""
    from pipeline.params import git_info

    g = git_info()
    return {"profile": str(params.get("profile") or "unknown profile"), "commit": g.commit, "dirty": g.dirty,
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def train_seed(checkpoint: Path) -> int | None:
    """The seed the evaluated model was trained with (its checkpoint's config; None if it has
    none): what a seed-aware interval groups a row's episodes by (lada.stats.seed_bootstrap)."""
    from lada.train import checkpoint as C
    seed = C.load(checkpoint, mmap=True)["config"].get("seed")
    return None if seed is None else int(seed)


def _fail(msg: str) -> None:
    """A bad argument or input: one line on stderr, exit 2, nothing written."""
    typer.echo(f"lada eval: {' '.join(str(msg).split())}", err=True)
    raise typer.Exit(code=2)


def _parse_tasks(tasks: str) -> list[int]:
    try:
        ids = [int(t) for t in tasks.split(",") if t.strip()]
    except ValueError:
        _fail(f"--tasks must be task ids joined by commas (e.g. 0,1), got {tasks!r}")
    if not ids:
        _fail(f"--tasks names no task: {tasks!r}")
    return ids


def _parse_run(name: str) -> tuple[str, int | None]:
    """``--variant``'s run name -> (variant, the seed a replica names; None for a bare name).
    ``scratch`` and names outside the registry pass through for :func:`check_request` to judge."""
    from lada.variants import parse_run
    try:
        return parse_run(name)
    except ValueError:
        return name, None


def replica(run_name: str, checkpoint: Path | None) -> tuple[str, int | None, dict[str, str]]:
    """A stage's run name and the checkpoint it evaluates (None: a served policy, whose seed the
    stage cannot read) -> (variant, the checkpoint's training seed, the stage run's tags). A seed
    replica's name (``<variant>-s<k>``) must match its checkpoint's seed: ValueError naming both
    otherwise, so a mislabelled model never enters a seed's row. ``lada eval`` and the cluster
    evaluator (pipeline.cluster) both judge it here."""
    variant, run_seed = _parse_run(run_name)
    seed = None if checkpoint is None else train_seed(checkpoint)
    if run_seed is not None and seed != run_seed:
        raise ValueError(f"--variant {run_name}: {checkpoint} was trained with seed {seed}, not {run_seed}")
    return variant, seed, {"variant": variant, **({"seed": str(seed)} if seed is not None else {})}


def check_checkpoint(path: Path) -> None:
    """Load the fine-tuned checkpoint and build its policy once, before any episode: a truncated,
    unreadable or non-fine-tuning checkpoint fails here (exit 2, the file and the problem in one line)."""
    from lada.policy import load_policy
    from lada.train import checkpoint as C
    try:
        ck = C.load(path, mmap=True)   # its kind; load_policy reads the weights
        if ck["kind"] != "finetune":
            raise ValueError(f"{path} is a {ck['kind']} checkpoint; lada eval needs a fine-tuned one "
                             f"(models/finetune/<variant>-<benchmark>/model.pt)")
        load_policy(str(path))
    except (ValueError, KeyError, TypeError, RuntimeError, OSError, EOFError) as e:
        msg = str(e) if str(path) in str(e) else f"{path}: {e}"
        _fail(f"bad checkpoint: {msg.splitlines()[0] if msg.strip() else type(e).__name__}")


def check_request(benchmark: str, variant: str, suites: list[str], task_ids: dict[str, list[int]] | None,
                  trials: Any, workers: int, params: dict[str, Any], checkpoint: Path | None) -> None:
    """Every argument against what exists, before the MLflow run opens or anything is written:
    the variant (params ``variants`` or the study's four, or ``scratch``), each task id in its
    suite, trials within the tasks' init states (>= 1), workers >= 1; then the checkpoint."""
    from lada.sim.base import get_suite
    from lada.train.config import VARIANTS
    known = sorted({*VARIANTS, *(params.get("variants") or []), "scratch"})
    if variant not in known:
        _fail(f"--variant {variant!r} is not a variant; known: {known}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        _fail(f"--workers must be >= 1, got {workers!r}")
    tasks = []
    for s in suites:
        ids = {t.task_id: t for t in get_suite(s)}
        wanted = sorted(ids) if task_ids is None else task_ids.get(s, [])
        bad = [i for i in wanted if i not in ids]
        if bad:
            _fail(f"{s} has no task(s) {bad}; its tasks are 0-{max(ids)}" if ids else f"{s} has no tasks")
        tasks += [ids[i] for i in wanted]
    if not tasks:
        _fail(f"no task selected in suites {suites} (tasks {task_ids})")
    if trials is not None:
        if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
            _fail(f"--trials (init states per task) must be >= 1, got {trials!r}; leave it out for all of them")
        most = min(t.num_inits for t in tasks)
        if trials > most:
            _fail(f"--trials {trials}: the selected tasks have {most} init states")
    if checkpoint is not None:
        check_checkpoint(checkpoint)


def eval_section(params: Mapping[str, Any], benchmark: str, variant: str | None = None) -> dict[str, Any]:
    """A copy of params ``eval.<benchmark>``, what every evaluation stage rolls out under, with its
    ``envs_per_worker`` taken from ``envs_per_worker_by_variant.<variant>`` where that names the
    variant: batched queries pay where the policy is a large share of a rollout (CLIP-RT*, queried
    at every step) and not where they only change float rounding (docs/measurements.md, Rollouts)."""
    section = dict((params.get("eval") or {}).get(benchmark) or {})
    per_variant = section.pop("envs_per_worker_by_variant", None) or {}
    # BadParameter, not _fail: every evaluation stage calls this, and each reports it under its own name
    if not isinstance(per_variant, dict):
        raise typer.BadParameter(f"params eval.{benchmark}.envs_per_worker_by_variant must map variants "
                                 f"to env counts, got {per_variant!r}")
    for v, n in per_variant.items():
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise typer.BadParameter(f"params eval.{benchmark}.envs_per_worker_by_variant.{v} must be an "
                                     f"int >= 1, got {n!r}")
    if variant is not None and variant in per_variant:
        section["envs_per_worker"] = per_variant[variant]
    return section


def run_evaluation(checkpoint: Path, tasks: list[Any], section: dict[str, Any], out: Path, run: Any,
                   trials: int | None, workers: int, params: dict[str, Any]) -> dict[str, Any]:
    """Roll one checkpoint out on ``tasks`` (resumable, records in ``out/episodes.parquet``)."""
    return run_evaluations({"policy": (checkpoint, tasks, out)}, section, run, trials, workers, params)["policy"]


def run_evaluations(plans: dict[str, tuple[Path, list[Any], Path]], section: dict[str, Any], run: Any,
                    trials: int | None, workers: int, params: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Roll several checkpoints out through one worker pool: ``plans`` maps a name to
    (checkpoint, tasks, out folder); records go to ``<out>/episodes.parquet`` (resumable).
    The protocol is each task's own, with params ``render`` (shared with the demonstrations) and
    then ``section['protocol']`` applied on top. Returns name -> summary."""
    from pipeline.params import render_options

    # Imported after the store check: the stage fails before any simulator is built.
    from lada.policy import load_policy
    from lada.serve import PolicyClientFactory
    from lada.sim.rollout import EvalRequest, evaluate_all

    n_videos = int(section.get("videos_per_task") or 0)
    inits = list(range(int(trials))) if trials else None
    requests = []
    for name, (checkpoint, tasks, out) in plans.items():
        out.mkdir(parents=True, exist_ok=True)
        # a ws:// URL is a `lada serve-policy` server: each worker opens its own connection
        factory = (PolicyClientFactory(checkpoint) if isinstance(checkpoint, str) and checkpoint.startswith(("ws://", "wss://"))
                   else functools.partial(load_policy, str(checkpoint)))
        requests.append(EvalRequest(name, factory, tasks,
                                    out / "episodes.parquet", inits, out / "videos" if n_videos > 0 else None))
    from pipeline.progress import Reporter

    done = [0]
    total = sum(len(inits) if inits else t.num_inits for _, tasks, _ in plans.values() for t in tasks)
    reporter = Reporter(f"eval {', '.join(plans)}", total=total, unit="episodes")

    def progress(name: str, rec: dict[str, Any]) -> None:
        done[0] += 1
        reporter.advance()
        run.log_fn({"episodes_done": done[0], "success": float(rec["success"])}, done[0])

    # One frame size per benchmark, the one its demonstrations were rendered at (params render.image_size)
    from pipeline.params import image_size

    sizes = {image_size(params, t.suite) for _, tasks, _ in plans.values() for t in tasks}
    if len(sizes) > 1:
        raise ValueError(f"one evaluation mixes benchmarks with different render.image_size: {sorted(map(str, sizes))}")
    size = {"image_size": sizes.pop()} if sizes and None not in sizes else {}
    with reporter:                 # counts this run's episodes (a resumed run's earlier ones are not redone)
        summaries = evaluate_all(requests, protocol={**render_options(params), **size, **(section.get("protocol") or {})} or None,
                                 workers=workers, videos_per_task=n_videos, progress=progress,
                                 envs_per_worker=int(section.get("envs_per_worker") or 1))
    for req in requests:
        if req.video_dir is not None and Path(req.video_dir).exists():
            run.log_artifact(req.video_dir, "videos" if len(requests) == 1 else f"videos/{req.name}")
    return summaries


def _served_policy(url: str, benchmark: str) -> dict[str, Any]:
    """The metadata of the `lada serve-policy` server at ``url``: fails (exit 2) when none answers
    or it serves another benchmark or action space than the simulator steps."""
    if not url.startswith(("ws://", "wss://")):
        _fail(f"--policy-url must be ws://HOST:PORT, got {url!r}")
    from lada.serve import server_metadata
    try:
        meta = server_metadata(url)
    except Exception as e:
        _fail(f"no policy server at {url}: {type(e).__name__}: {e}")
    if meta.get("action_space") != "osc_pose":
        _fail(f"{url} serves action space {meta.get('action_space')!r}; the simulator steps osc_pose")
    if meta.get("benchmark") not in (benchmark, "unknown", None):
        _fail(f"{url} serves a {meta.get('benchmark')} checkpoint, not {benchmark}")
    keep = ("checkpoint", "checkpoint_sha256", "variant", "benchmark", "action_space", "chunk", "inputs")
    return {"url": url, **{k: meta.get(k) for k in keep}}


def eval(  # noqa: A001 -- the stage is called `lada eval`
    benchmark: str = typer.Option(..., help="libero | mimicgen"),
    checkpoint: Optional[Path] = typer.Option(None, help="fine-tuned checkpoint (models/finetune/<variant>-<benchmark>/model.pt)"),
    policy_url: Optional[str] = typer.Option(None, help="evaluate through a `lada serve-policy` server (ws://HOST:PORT) instead of --checkpoint"),
    variant: str = typer.Option(..., help="variant id (lada, no_scl, no_aw, clip_rt), or a seed replica <variant>-s<seed> "
                                          "(lada-s1): names the run; the variant names the table row"),
    suites: Optional[list[str]] = typer.Option(None, help="suites to evaluate (default: params eval.<benchmark>.suites)"),
    out: Path = typer.Option(..., help="folder for episodes.parquet, summary.json and videos/"),
    metrics: Optional[Path] = typer.Option(None, help="DVC metrics JSON (default reports/metrics/eval_<benchmark>@<variant>.json)"),
    trials: Optional[int] = typer.Option(None, help="init states per task (default: params, else all 50)"),
    workers: Optional[int] = typer.Option(None, help="rollout processes (default: params, else CPU count)"),
    tasks: Optional[str] = typer.Option(None, help="task ids within each suite, e.g. 0,1 (default: params eval.<benchmark>.tasks, else all)"),
    envs_per_worker: Optional[int] = typer.Option(None, help="envs each worker steps, batching their policy queries (default: params, else 1)"),
    perturb: Optional[list[str]] = typer.Option(None, help="visual perturbation family:magnitude, repeatable, e.g. "
                                                "camera:0.05 (LIBERO; docs/robustness.md; default: params "
                                                "eval.<benchmark>.protocol.perturb, else none)"),
) -> None:
    """Evaluate one checkpoint: per-task and per-suite success with Wilson 95% intervals."""
    if benchmark not in BENCHMARKS:
        raise typer.BadParameter(f"--benchmark must be one of {BENCHMARKS}, got {benchmark!r}")
    if (checkpoint is None) == (policy_url is None):
        _fail("give exactly one of --checkpoint and --policy-url")
    if checkpoint is not None and not checkpoint.is_file():
        raise typer.BadParameter(f"checkpoint not found: {checkpoint}")
    served = _served_policy(policy_url, benchmark) if policy_url else None
    from pipeline import tracking
    from pipeline.params import load_params, repo_root

    params = load_params() if (repo_root() / "params.yaml").exists() else {}
    run_name, variant = variant, _parse_run(variant)[0]
    section = eval_section(params, benchmark, variant)
    if envs_per_worker is not None:
        section["envs_per_worker"] = envs_per_worker
    chosen = _suites_for(benchmark, suites, section)
    perturbations = _perturbations(benchmark, perturb, section)
    n_trials = trials if trials is not None else section.get("trials")
    n_workers = workers if workers is not None else int(section.get("workers") or os.cpu_count() or 1)
    metrics_path = metrics or _default_metrics(benchmark, run_name, chosen, perturbations, out)
    stage = f"eval_{benchmark}"
    # task ids: one list for every suite, or {suite: [ids]}; None = every task
    task_ids = _parse_tasks(tasks) if tasks else section.get("tasks")
    if task_ids is not None and not isinstance(task_ids, dict):
        task_ids = {s: list(task_ids) for s in chosen}
    check_request(benchmark, variant, chosen, task_ids, n_trials, n_workers, params, checkpoint)
    try:
        variant, seed, tags = replica(run_name, None if served is not None else checkpoint)
    except ValueError as e:
        _fail(str(e))
    with tracking.stage_run(stage, run_name, params, keys=[k for k in ("profile", "eval") if k in params],
                            tags=tags) as run:
        from lada.policy import checkpoint_inputs
        from lada.sim.base import get_suite

        chosen_tasks = [t for s in chosen for t in get_suite(s)
                        if task_ids is None or t.task_id in task_ids.get(s, [])]
        summary = run_evaluation(policy_url or checkpoint, chosen_tasks, section, out, run, n_trials, n_workers, params)
        result = {"benchmark": benchmark, "variant": variant, "run": run_name,
                  "checkpoint": str(checkpoint) if served is None else served["checkpoint"],
                  **({"policy_server": served} if served is not None else {}),
                  # what the policy read besides the instruction (the tables' notes name it)
                  "policy_inputs": list(served.get("inputs") or ("image",)) if served is not None
                  else list(checkpoint_inputs(checkpoint)),
                  "train_seed": seed,
                  **provenance(params), "suites": chosen, "tasks": task_ids,
                  "trials_per_task": n_trials, "perturb": list(perturbations), **summary}
        # summary.json and the DVC metrics file are one record: both name the host they ran on.
        from lada.hostinfo import host_info
        from pipeline.outputs import write_metrics
        result["host"] = host_info()
        write_metrics(out / "summary.json", result)
        run.log_metrics_json(metrics_path, result)
    typer.echo(f"{stage}@{run_name}: overall {result['overall']['success_rate']:.3f} "
               f"over {result['overall']['episodes']} episodes -> {metrics_path}")


COMMANDS = {"eval": eval}
