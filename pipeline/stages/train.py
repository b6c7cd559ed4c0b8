"""`lada pretrain` and `lada finetune`: read params.yaml, build the typed config, call lada.train,
write the metrics JSON (rank 0 only under torchrun). Orchestration only.

params.yaml sections read: ``model``, ``primitives``, ``pretrain`` (with optional per-variant
overrides under ``pretrain.variants.<variant>``) and ``finetune`` (with per-benchmark
``finetune.benchmarks.<benchmark>``: ``sources``, ``chunk`` and any overrides). ``chunk``,
``freeze`` and ``inputs`` given in ``finetune`` or a benchmark override the ``model`` section for
fine-tuning only (MimicGen's policies read the wrist frame and the robot state, as its protocol).
The top-level ``seed`` (``$LADA_SEED`` overrides it) is every run's seed, but for a seed replica:
``--variant <variant>-s<seed>`` (``lada-s1``, :func:`lada.variants.parse_run`) trains ``<variant>``
with that seed, under that run name (its folders, metrics, curves and MLflow run).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any, Iterator, Optional

import typer


def _fail(msg: str) -> None:
    """A params or argument error: one line on stderr, exit 2, before any training."""
    typer.echo(" ".join(str(msg).split()), err=True)
    raise typer.Exit(code=2)


def _read(params: Path) -> dict[str, Any]:
    from pipeline.params import load_params
    if not params.is_file():
        _fail(f"params file not found: {params}")
    try:
        return load_params(params)        # + the optional overlay and $LADA_SEED
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


@contextlib.contextmanager
def _config_errors(params: Path, section: str, override: tuple[str, dict[str, Any]] | None = None) -> Iterator[None]:
    """A config error as ``<file>: <section>.<key>: expected ..., found ...`` (the key under the
    override's path when the override sets it), exit 2."""
    try:
        yield
    except (ValueError, TypeError) as e:
        msg = str(e)
        head = msg.split(":", 1)[0].split(".", 1)[0]
        where = override[0] if override is not None and head in override[1] else section
        _fail(f"{params}: {where}.{msg}" if head.isidentifier() and ":" in msg else f"{params}: {where}: {msg}")


def _seed(p: dict[str, Any]) -> dict[str, Any]:
    """The run's seed: params' top-level ``seed`` (``$LADA_SEED`` already applied by load_params)."""
    return {"seed": p["seed"]} if p.get("seed") is not None else {}


def _run(name: str, p: dict[str, Any], allow_scratch: bool = False) -> tuple[str, dict[str, Any], dict[str, str]]:
    """A run name (``lada``, ``lada-s1``; ``scratch`` where allowed) -> (its variant, the params as
    the run sees them: a replica's seed in place of the top-level one, so its logged params and
    params hash say what it trained with, and the MLflow tags that group a variant's seeds)."""
    from lada.variants import parse_run
    if allow_scratch and name == "scratch":
        return name, p, {"variant": name}
    try:
        variant, seed = parse_run(name)
    except ValueError as e:
        _fail(str(e))
    if seed is not None:
        p = {**p, "seed": seed}
    return variant, p, {"variant": variant, "seed": str(p.get("seed", ""))}


def _printer(every: int, track: Any = None, total: int | None = None, label: str = "train"):
    """Print every N steps (and every held-out evaluation), with steps done of ``total``, the rate
    and the time left; send every step to MLflow."""
    from pipeline.progress import Reporter
    pace = Reporter(label, total=total, unit="steps", every_s=float("inf")).__enter__()   # a clock, prints nothing
    seen = [0]

    def log(metrics: dict[str, float], step: int) -> None:
        if track is not None:
            track(metrics, step)
        if step > seen[0]:                       # training rows only (a held-out row repeats its step)
            pace.advance(step - seen[0])
            seen[0] = step
        if step % every == 0 or any(k.startswith("heldout.") for k in metrics):
            shown = {k: round(v, 4) for k, v in metrics.items()}
            typer.echo(f"{pace.line()}\n  step {step}: {shown}")
    return log


@contextlib.contextmanager
def _tracked(stage: str, item: str, params: dict[str, Any], keys: list[str], curves: Path,
             tags: dict[str, str] | None = None) -> Iterator[Any]:
    """One MLflow run per stage execution, on rank 0 only (other ranks compute, they do not log)."""
    if not _main_rank():
        yield None
        return
    from pipeline import tracking
    with tracking.stage_run(stage, item, params, keys=[k for k in keys if k in params], curve_path=curves,
                            tags=tags) as run:
        yield run


def _outputs(stage: str, item: str, default_out: Path, out: Optional[Path], metrics: Optional[Path],
             curves: Optional[Path]) -> tuple[Path, Path, Path]:
    """(run folder, metrics JSON, curve CSV). With none of them given: the paths dvc.yaml declares
    (``models/...``, ``reports/metrics/<stage>@<item>.json``, ``reports/curves/<stage>@<item>.csv``;
    ``$LADA_CURVES_DIR`` moves the curve folder). Otherwise what is not given follows what is, so a
    run outside DVC never writes a tracked report: ``--metrics M`` puts the curve at ``M`` with a
    ``.csv`` suffix, ``--curves C`` alone the metrics at ``C`` with ``.json``; ``--out X`` alone puts
    both in ``X`` (``metrics.json``, ``curve.csv``)."""
    if out is None and metrics is None and curves is None:
        return (default_out, Path("reports/metrics") / f"{stage}@{item}.json",
                Path(os.environ.get("LADA_CURVES_DIR", "reports/curves")) / f"{stage}@{item}.csv")
    run_dir = out or default_out
    if curves is None:
        curves = metrics.with_suffix(".csv") if metrics is not None else run_dir / "curve.csv"
    if metrics is None:
        metrics = run_dir / "metrics.json" if out is not None else curves.with_suffix(".json")
    return run_dir, metrics, curves


def _main_rank() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


RESUME_AUTO_HELP = ("continue <out>/checkpoints/last.pt only if it is an unfinished run of the same config, "
                    "code and data, else start over (what dvc.yaml's training stages run)")


def _resume_mode(resume: bool, resume_auto: bool) -> bool | str:
    resume_auto = resume_auto is True          # called as a function, an unset option is its OptionInfo
    if resume and resume_auto:
        raise typer.BadParameter("give --resume (always continue) or --resume-auto (continue if unchanged), not both")
    return "auto" if resume_auto else resume


def pretrain(
    variant: str = typer.Option("lada", help="lada | no_scl | no_aw | clip_rt, or a seed replica <variant>-s<seed>"),
    params: Path = typer.Option(Path("params.yaml"), help="params file"),
    out: Optional[Path] = typer.Option(None, help="run folder (default models/pretrain/<variant>)"),
    metrics: Optional[Path] = typer.Option(None, help="metrics JSON (default reports/metrics/pretrain@<variant>.json; "
                                                      "<out>/metrics.json when --out is given)"),
    curves: Optional[Path] = typer.Option(None, help="step-wise curve CSV (default reports/curves/pretrain@<variant>.csv; "
                                                     "beside --metrics, or <out>/curve.csv, when those are given)"),
    resume: bool = typer.Option(False, "--resume", help="continue from <out>/checkpoints/last.pt"),
    resume_auto: bool = typer.Option(False, "--resume-auto", help=RESUME_AUTO_HELP),
    log_every: int = typer.Option(10, help="print every N steps"),
) -> None:
    """Contrastive pretraining of one variant."""
    from lada.train import PretrainConfig
    from lada.train import pretrain as run
    mode = _resume_mode(resume, resume_auto)
    name = variant
    variant, p, tags = _run(name, _read(params))
    section = dict(p.get("pretrain") or {})
    overrides = (section.pop("variants", None) or {}).get(variant, {})
    with _config_errors(params, "pretrain", (f"pretrain.variants.{variant}", overrides)):
        cfg = PretrainConfig.from_dict({**section, **overrides, **_seed(p), "variant": variant,
                                        "model": p.get("model") or {}, "primitives": p.get("primitives") or {}})
    out, metrics, curves = _outputs("pretrain", name, Path("models/pretrain") / name, out, metrics, curves)
    with _tracked("pretrain", name, p, ["seed", "model", "primitives", "pretrain"], curves, tags) as tr:
        result = run(cfg, out, log_fn=_printer(log_every, tr and tr.log_fn, cfg.steps, f"pretrain@{name}"),
                     resume=mode)
        result = {**result, "run": name, "variant": variant, "seed": cfg.seed}   # what the tables group by
        if tr is not None:
            tr.log_metrics_json(metrics, result)
            tr.log_checkpoint(out / "model.pt", f"pretrain-{name}", {"heldout": result.get("heldout")}, cfg.to_dict(),
                              model_type="lada-pretrain", load=f"lada finetune --pretrained {out / 'model.pt'}")


def finetune(
    variant: str = typer.Option("lada", help="lada | no_scl | no_aw | clip_rt, a seed replica <variant>-s<seed> "
                                             "(its pretraining and seed), or scratch (no pretraining)"),
    benchmark: str = typer.Option(..., help="a key of params finetune.benchmarks, or several joined by commas "
                                            "(run one after another in this process, one MLflow run each)"),
    params: Path = typer.Option(Path("params.yaml"), help="params file"),
    pretrained: Optional[Path] = typer.Option(None, help="checkpoint (default models/pretrain/<variant>/model.pt)"),
    out: Optional[Path] = typer.Option(None, help="run folder (default models/finetune/<variant>-<benchmark>)"),
    metrics: Optional[Path] = typer.Option(None, help="metrics JSON (default reports/metrics/finetune@<variant>-<benchmark>.json; "
                                                      "<out>/metrics.json when --out is given)"),
    curves: Optional[Path] = typer.Option(None, help="step-wise curve CSV (default reports/curves/finetune@<variant>-<benchmark>.csv; "
                                                     "beside --metrics, or <out>/curve.csv, when those are given)"),
    resume: bool = typer.Option(False, "--resume", help="continue from <out>/checkpoints/last.pt"),
    resume_auto: bool = typer.Option(False, "--resume-auto", help=RESUME_AUTO_HELP),
    log_every: int = typer.Option(10, help="print every N steps"),
) -> None:
    """Fine-tune one variant on one benchmark, or on several in turn (L1 action chunks; CLIP-RT* for clip_rt).

    Several benchmarks share one process so that short runs (the studies' 50-step fine-tunes) do
    not each pay the interpreter, torch and MLflow start-up (~9 s a process on 2 cores)."""
    mode = _resume_mode(resume, resume_auto)
    run_name = variant
    variant, p, tags = _run(run_name, _read(params), allow_scratch=True)
    names = [b.strip() for b in benchmark.split(",") if b.strip()]
    known = sorted((p.get("finetune") or {}).get("benchmarks") or {})
    unknown = [b for b in names if b not in known]
    if not names or unknown:
        raise typer.BadParameter(f"benchmark(s) {unknown or benchmark!r} not in {params}: finetune.benchmarks has {known}")
    if len(names) > 1 and (out or metrics or curves):
        raise typer.BadParameter("--out, --metrics and --curves name one run: give them with a single --benchmark")
    pretrained = None if variant == "scratch" else pretrained or Path("models/pretrain") / run_name / "model.pt"
    cfgs = [_finetune_config(p, params, variant, b, pretrained) for b in names]   # every config checked first
    for b, cfg in zip(names, cfgs):
        _finetune_one(p, cfg, f"{run_name}-{b}", out, metrics, curves, mode, log_every, tags)


def _finetune_config(p: dict[str, Any], params_path: Path, variant: str, benchmark: str,
                     pretrained: Optional[Path]) -> Any:
    from lada.train import FinetuneConfig
    from lada.variants import finetune_objective
    section = dict(p.get("finetune") or {})
    bench = dict((section.pop("benchmarks", None) or {})[benchmark] or {})
    model = dict(p.get("model") or {})
    for key in ("chunk", "freeze", "inputs"):   # fine-tuning's own model keys: section, then benchmark
        for src in (section, bench):
            if key in src:
                model[key] = src.pop(key)
    ckpt = None if pretrained is None else str(pretrained)
    with _config_errors(params_path, "finetune", (f"finetune.benchmarks.{benchmark}", bench)):
        return FinetuneConfig.from_dict({**section, **bench, **_seed(p), "model": model,
                                         "primitives": p.get("primitives") or {}, "pretrained": ckpt,
                                         "objective": finetune_objective(variant)})


def _finetune_one(p: dict[str, Any], cfg: Any, name: str, out: Optional[Path], metrics: Optional[Path],
                  curves: Optional[Path], resume: bool | str, log_every: int, tags: dict[str, str]) -> None:
    from lada.train import finetune as run
    out, metrics, curves = _outputs("finetune", name, Path("models/finetune") / name, out, metrics, curves)
    with _tracked("finetune", name, p, ["seed", "model", "primitives", "finetune"], curves, tags) as tr:
        result = run(cfg, out, log_fn=_printer(log_every, tr and tr.log_fn, cfg.steps, f"finetune@{name}"),
                     resume=resume)
        if tr is not None:
            tr.log_metrics_json(metrics, result)
            tr.log_checkpoint(out / "model.pt", f"finetune-{name}", {"heldout": result.get("heldout")}, cfg.to_dict(),
                              model_type="lada-finetune")


COMMANDS = {"pretrain": pretrain, "finetune": finetune}
