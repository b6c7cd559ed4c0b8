"""`lada eval_robustness --variant V`: Table 1's LIBERO checkpoint on Table 1's tasks under each
perturbation family of params ``robustness``, paired episode by episode with its unperturbed
evaluation (``eval_libero@V``), beside the scripted experts on the same perturbed episodes.

params.yaml section read::

    robustness:
      trials: 5                       # init states 0..trials-1 of each of eval.libero.tasks
      families:                       # name -> one perturbation
        swap: {pro: swap}             # the LIBERO-PRO suites <suite>_swap (same tasks, same order)
        light: {perturb: "light:0.5"} # a visual family of lada.sim.perturb (docs/robustness.md)

A ``pro`` family evaluates the LIBERO-PRO version of each of ``eval.libero.suites`` (its own BDDL
and init states, the base suite's protocol); a ``perturb`` family the base suites with the
perturbation drawn per episode. Episodes pair with the unperturbed ones by (base suite, task, init
index): for a visual family that is the same physical episode, for a PRO family the same task and
init index of the perturbed scene. The experts act on simulator state, which a visual family does
not change (tests/test_perturb.py: trajectories bit-identical), so for those they run the base
suites' episodes; for a PRO family its suites'. Also reads ``eval.libero`` (tasks, suites,
workers, envs_per_worker) and ``render``. Writes ``<out>/<family>/episodes.parquet`` (resumable)
and ``reports/metrics/eval_robustness@<variant>.json``, which `lada tables` turns into
``reports/tables/robustness.{md,tex}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Optional

import typer

FAMILY_KINDS = ("pro", "perturb")


def parse_families(spec: Any) -> dict[str, dict[str, str]]:
    """params ``robustness.families`` -> {name: {"pro": perturbation} | {"perturb": "family:magnitude"}},
    checked: each entry names exactly one kind, a known LIBERO-PRO perturbation or a valid visual
    spec (canonical form). ValueError names the entry."""
    from lada.sim.base import LIBERO_PRO_PERTURBATIONS
    from lada.sim.perturb import canonical

    if not isinstance(spec, Mapping) or not spec:
        raise ValueError(f"robustness.families must map names to perturbations, got {spec!r}")
    out: dict[str, dict[str, str]] = {}
    for name, entry in spec.items():
        if not isinstance(entry, Mapping) or len(entry) != 1 or next(iter(entry)) not in FAMILY_KINDS:
            raise ValueError(f"robustness.families.{name}: give exactly one of {FAMILY_KINDS}, got {entry!r}")
        kind, value = next(iter(entry.items()))
        if kind == "pro":
            if value not in LIBERO_PRO_PERTURBATIONS:
                raise ValueError(f"robustness.families.{name}: pro must be one of {list(LIBERO_PRO_PERTURBATIONS)}, "
                                 f"got {value!r}")
            out[str(name)] = {"pro": str(value)}
        else:
            chosen = canonical(value)
            if len(chosen) != 1:
                raise ValueError(f"robustness.families.{name}: one visual perturbation per family, got {value!r}")
            out[str(name)] = {"perturb": chosen[0]}
    return out


def family_suites(family: Mapping[str, str], suites: list[str]) -> list[str]:
    """The suites a family evaluates: the LIBERO-PRO version of each base suite, or the base suites."""
    return [f"{s}_{family['pro']}" for s in suites] if "pro" in family else list(suites)


def base_key(key: str) -> str:
    """``<suite>/<task>/<init>`` with a LIBERO-PRO suite replaced by its base suite: the pairing key."""
    from lada.sim.libero import base_suite

    suite, rest = key.split("/", 1)
    return f"{base_suite(suite)}/{rest}"


def paired_block(perturbed: Mapping[str, int], unperturbed: Mapping[str, int], where: str) -> dict[str, Any]:
    """The unperturbed outcomes of the perturbed episodes (by base key) and perturbed − unperturbed
    in points with Newcombe's paired interval. An episode with no unperturbed partner is an error
    naming it: the drop would silently cover fewer episodes than the cell."""
    from lada.stats import paired_difference, wilson_interval

    pert = {base_key(k): int(v) for k, v in perturbed.items()}
    missing = sorted(set(pert) - set(unperturbed))
    if missing:
        raise ValueError(f"{where}: no unperturbed episode for {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                         f"(eval_libero must run every task and init state that robustness.trials selects)")
    ref = {k: int(unperturbed[k]) for k in pert}
    n, k = len(ref), sum(ref.values())
    lo, hi = wilson_interval(k, n)
    d = paired_difference(pert, ref)
    return {"unperturbed": {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [lo, hi]},
            "drop": {"diff": d.diff, "ci95": [d.lo, d.hi], "episodes": d.n}}


def _expert_block(suites: list[str], task_ids: Mapping[str, list[int]], inits: list[int], workers: int,
                  base: list[str]) -> dict[str, Any]:
    from lada.sim.demos import report
    from lada.stats import wilson_interval

    outcomes: dict[str, int] = {}
    for suite, b in zip(suites, base):
        for tid, res in report(suite, task_ids.get(b, []), inits, workers=workers).items():
            outcomes.update({f"{b}/{tid}/{i}": int(ok) for i, ok in zip(inits, res)})
    n, k = len(outcomes), sum(outcomes.values())
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [lo, hi],
            "outcomes": dict(sorted(outcomes.items()))}


def eval_robustness(
    variant: str = typer.Option(..., help="variant whose LIBERO fine-tune (Table 1's) is perturbed"),
    checkpoint: Optional[Path] = typer.Option(None, help="default models/finetune/<variant>-libero/model.pt"),
    unperturbed: Optional[Path] = typer.Option(None, help="its unperturbed evaluation (default "
                                               "reports/metrics/eval_libero@<variant>.json)"),
    out: Path = typer.Option(Path("data/eval/robustness"), help="episode records folder (<out>/<variant>/<family>)"),
    metrics: Optional[Path] = typer.Option(None, help="default reports/metrics/eval_robustness@<variant>.json"),
) -> None:
    """Success under each perturbation family, its paired drop, and the experts' success beside it."""
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import check_request, provenance, run_evaluations

    params = load_params()
    r = dict(params.get("robustness") or {})
    section = dict((params.get("eval") or {}).get("libero") or {})
    try:
        families = parse_families(r.get("families"))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    trials = r.get("trials")
    from lada.sim.base import get_suite

    suites = list(section.get("suites") or [])
    tasks_param = section.get("tasks")              # {suite: [ids]}, or null: every task (the paper's)
    task_ids = ({s: [t.task_id for t in get_suite(s)] for s in suites} if tasks_param is None
                else {s: list(v) for s, v in dict(tasks_param).items()})
    if not suites or not all(s in task_ids for s in suites):
        raise typer.BadParameter("params eval.libero.suites and eval.libero.tasks must name Table 1's tasks "
                                 "(one list of task ids per suite, or null for all)")
    ckpt = checkpoint or Path("models/finetune") / f"{variant}-libero" / "model.pt"
    ref_path = unperturbed or Path("reports/metrics") / f"eval_libero@{variant}.json"
    if not ref_path.is_file():
        raise typer.BadParameter(f"unperturbed results not found: {ref_path} (run eval_libero@{variant})")
    reference = json.loads(ref_path.read_text()).get("episodes")
    if not isinstance(reference, dict) or not reference:
        raise typer.BadParameter(f"{ref_path} has no per-episode outcomes ('episodes')")
    workers = int(section.get("workers") or 1)
    for fam in families.values():
        pro_ids = {f"{s}_{fam['pro']}": task_ids[s] for s in suites} if "pro" in fam else task_ids
        check_request("libero", variant, family_suites(fam, suites), pro_ids, trials, workers, params, None)
    inits = list(range(int(trials))) if trials else None
    with tracking.stage_run("eval_robustness", variant, params, keys=["profile", "robustness"]) as run:
        blocks: dict[str, Any] = {}
        for name, fam in families.items():
            chosen = family_suites(fam, suites)
            tasks = [t for s, b in zip(chosen, suites) for t in get_suite(s) if t.task_id in task_ids[b]]
            fam_section = dict(section)
            if "perturb" in fam:
                fam_section["protocol"] = {**dict(section.get("protocol") or {}), "perturb": [fam["perturb"]]}
            summary = run_evaluations({name: (ckpt, tasks, out / variant / name)}, fam_section, run, trials,
                                      workers, params)[name]
            expert_suites = chosen if "pro" in fam else suites
            expert = _expert_block(expert_suites, task_ids, inits or list(range(min(t.num_inits for t in tasks))),
                                   workers, suites)
            blocks[name] = {"spec": fam, "suites": chosen, "overall": summary["overall"],
                            "per_suite": summary["per_suite"], "episodes": summary["episodes"],
                            **paired_block(summary["episodes"], reference, f"{name} ({ref_path})"),
                            "expert": expert}
            typer.echo(f"{name}: {summary['overall']['successes']}/{summary['overall']['episodes']} "
                       f"(unperturbed {blocks[name]['unperturbed']['successes']}), expert "
                       f"{expert['successes']}/{expert['episodes']}")
        result = {"benchmark": "robustness", "variant": variant, "checkpoint": str(ckpt), **provenance(params),
                  "unperturbed_source": str(ref_path), "suites": suites, "tasks": task_ids,
                  "trials_per_task": trials, "family_order": list(blocks), "families": blocks}
        run.log_metrics_json(metrics or Path("reports/metrics") / f"eval_robustness@{variant}.json", result)


COMMANDS = {"eval_robustness": eval_robustness}
