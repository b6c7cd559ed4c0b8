"""The paper's two transfer studies, as stages over checkpoints that `lada finetune` wrote.

* `lada eval_generalization --variant V` (LIBERO-Goal): the checkpoint of each bar of params
  ``generalization.models`` (each training-data ratio's, and the control's) is rolled out on the
  cross-task and on the similar-task held-out instructions, the same init states for every bar.
* `lada mimicgen_multitask --variant V`: single-task checkpoints (``finetune.benchmarks.single_<F>``)
  on their own task, beside the multi-task checkpoint's per-task results from `eval_mimicgen@V`.

params.yaml sections read: ``generalization`` and ``multitask`` (and ``eval.<benchmark>`` for
workers and protocol). Output formats are the ones `lada tables` reads.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import typer


def _finish(run: Any, path: Path, result: dict[str, Any]) -> None:
    run.log_metrics_json(path, result)
    typer.echo(json.dumps({k: v for k, v in result.items() if k in ("settings", "modes")}, default=str)[:2000])


def generalization_bars(g: dict[str, Any]) -> dict[str, str]:
    """params ``generalization`` -> bar ("0", "20", "50", "100": a ratio, from ``models.r<ratio>``;
    "control") -> the fine-tuning benchmark whose checkpoint it rolls out (``models/finetune/<variant>-<benchmark>``): every ratio
    of ``ratios``, then the control bar. A ratio without a model is a ValueError naming it."""
    models = {str(k): str(v) for k, v in dict(g.get("models") or {}).items()}
    ratios = [str(int(r)) for r in g.get("ratios", [0, 20, 50, 100])]
    missing = [f"r{r}" for r in ratios if f"r{r}" not in models]
    if missing:
        raise ValueError(f"params generalization.models has no fine-tune for {missing}")
    return {**{r: models[f"r{r}"] for r in ratios}, **({"control": models["control"]} if "control" in models else {})}


def eval_generalization(
    variant: str = typer.Option(..., help="variant whose generalization fine-tunes are evaluated"),
    models: Path = typer.Option(Path("models/finetune"), help="folder of fine-tuned runs"),
    out: Path = typer.Option(Path("data/eval/generalization"), help="episode records folder"),
    metrics: Optional[Path] = typer.Option(None, help="default reports/metrics/eval_generalization@<variant>.json"),
) -> None:
    """Cross-task and similar-task generalization on LIBERO-Goal: each training-data ratio's model
    and the control bar's, zero-shot on the held-out instructions (params generalization)."""
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import eval_section, provenance, run_evaluations

    params = load_params()
    g = dict(params.get("generalization") or {})
    section = eval_section(params, "libero", variant)
    settings = {"cross_task": list(g.get("cross_task") or []), "similar_task": list(g.get("similar_task") or [])}
    if not all(settings.values()):
        raise typer.BadParameter("params generalization.cross_task and .similar_task must list instructions")
    try:
        bars = generalization_bars(g)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    with tracking.stage_run("eval_generalization", variant, params, keys=["profile", "generalization"]) as run:
        from lada.sim.base import get_suite

        suite = get_suite(str(g.get("suite", "libero_goal")))
        by_instr = {t.instruction: t for t in suite}
        unknown = [i for v in settings.values() for i in v if i not in by_instr]
        if unknown:
            raise typer.BadParameter(f"held-out instructions not in {g.get('suite')}: {unknown}")
        # every bar x setting through one worker pool: the same init states, so bars and variants pair;
        # episodes under <out>/<variant>/r<ratio>/<setting> and <out>/<variant>/control/<setting>
        plans = {f"{bar}/{setting}": (models / f"{variant}-{bench}" / "model.pt", [by_instr[i] for i in instrs],
                                      out / variant / (bar if bar == "control" else f"r{bar}") / setting)
                 for bar, bench in bars.items() for setting, instrs in settings.items()}
        summaries = run_evaluations(plans, section, run, g.get("trials"), int(section.get("workers") or 1), params)
        # each bar's overall block and its outcomes (episode key -> 0|1), which the figure pairs
        blocks = {setting: {bar: {**summaries[f"{bar}/{setting}"]["overall"],
                                  "outcomes": summaries[f"{bar}/{setting}"]["episodes"]} for bar in bars}
                  for setting in settings}
        result = {"benchmark": "generalization", "variant": variant, **provenance(params),
                  "instructions": settings, "reading": str(g.get("reading") or ""), "models": bars,
                  "settings": blocks}
        _finish(run, metrics or Path("reports/metrics") / f"eval_generalization@{variant}.json", result)


def mimicgen_multitask(
    variant: str = typer.Option(..., help="variant whose single_<family> fine-tunes are evaluated"),
    multi_metrics: Optional[Path] = typer.Option(None, help="eval_mimicgen metrics of the multi-task model"),
    models: Path = typer.Option(Path("models/finetune"), help="folder of fine-tuned runs"),
    out: Path = typer.Option(Path("data/eval/multitask"), help="episode records folder"),
    metrics: Optional[Path] = typer.Option(None, help="default reports/metrics/mimicgen_multitask@<variant>.json"),
) -> None:
    """Single-task vs multi-task training on Stack, StackThree and Threading (MimicGen)."""
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import eval_section, provenance, run_evaluations

    params = load_params()
    m = dict(params.get("multitask") or {})
    section = eval_section(params, "mimicgen", variant)
    families = dict(m.get("tasks") or {"Stack": "Stack_D0", "StackThree": "StackThree_D0",
                                        "Threading": "Threading_D0"})
    multi_path = multi_metrics or Path("reports/metrics") / f"eval_mimicgen@{variant}.json"
    if not multi_path.is_file():
        raise typer.BadParameter(f"multi-task results not found: {multi_path} (run eval_mimicgen@{variant})")
    multi = json.loads(multi_path.read_text())
    with tracking.stage_run("mimicgen_multitask", variant, params, keys=["profile", "multitask"]) as run:
        from lada.sim.base import get_suite

        plans = {family: (models / f"{variant}-single_{family}" / "model.pt", get_suite(suite), out / variant / family)
                 for family, suite in families.items()}
        summaries = run_evaluations(plans, section, run, section.get("trials"), int(section.get("workers") or 1),
                                    params)
        single = {family: summaries[family]["overall"] for family in families}
        missing = [s for s in families.values() if s not in multi.get("per_suite", {})]
        if missing:
            raise typer.BadParameter(f"{multi_path} has no results for {missing}")
        modes = {"single": single, "multi": {f: multi["per_suite"][s] for f, s in families.items()}}
        result = {"benchmark": "mimicgen_multitask", "variant": variant, **provenance(params),
                  "tasks": families, "modes": modes}
        _finish(run, metrics or Path("reports/metrics") / f"mimicgen_multitask@{variant}.json", result)


COMMANDS = {"eval_generalization": eval_generalization, "mimicgen_multitask": mimicgen_multitask}
