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
from typing import Any, Callable, Mapping, Optional

import typer

FAMILY_KINDS = ("pro", "perturb")             # robustness.families: LIBERO-PRO suites or a visual family
TWIN_FAMILY_KINDS = ("suite", "perturb")      # twin.families: another scene distribution or a visual family


def parse_families(spec: Any, kinds: tuple[str, ...] = FAMILY_KINDS, where: str = "robustness.families"
                   ) -> dict[str, dict[str, str]]:
    """params ``robustness.families`` (or ``twin.families``) -> {name: {kind: value}}, checked: each
    entry names exactly one of ``kinds``: ``pro``, a known LIBERO-PRO perturbation; ``suite``, a
    registered suite of the twin; ``perturb``, a valid visual spec (canonical form). ValueError
    names the entry."""
    from lada.sim.base import LIBERO_PRO_PERTURBATIONS, TWIN_SUITES
    from lada.sim.perturb import canonical

    if not isinstance(spec, Mapping) or not spec:
        raise ValueError(f"{where} must map names to perturbations, got {spec!r}")
    out: dict[str, dict[str, str]] = {}
    for name, entry in spec.items():
        if not isinstance(entry, Mapping) or len(entry) != 1 or next(iter(entry)) not in kinds:
            raise ValueError(f"{where}.{name}: give exactly one of {kinds}, got {entry!r}")
        kind, value = next(iter(entry.items()))
        if kind == "pro":
            if value not in LIBERO_PRO_PERTURBATIONS:
                raise ValueError(f"{where}.{name}: pro must be one of {list(LIBERO_PRO_PERTURBATIONS)}, got {value!r}")
            out[str(name)] = {"pro": str(value)}
        elif kind == "suite":
            if value not in TWIN_SUITES:
                raise ValueError(f"{where}.{name}: suite must be one of {TWIN_SUITES}, got {value!r}")
            out[str(name)] = {"suite": str(value)}
        else:
            chosen = canonical(value)
            if len(chosen) != 1:
                raise ValueError(f"{where}.{name}: one visual perturbation per family, got {value!r}")
            out[str(name)] = {"perturb": chosen[0]}
    return out


def family_suites(family: Mapping[str, str], suites: list[str]) -> list[str]:
    """The suites a family evaluates: the LIBERO-PRO version of each base suite, the twin's named
    suite, or the base suites."""
    if "pro" in family:
        return [f"{s}_{family['pro']}" for s in suites]
    return [family["suite"]] if "suite" in family else list(suites)


def base_key(key: str) -> str:
    """``<suite>/<task>/<init>`` with a LIBERO-PRO suite replaced by its base suite: the pairing key."""
    from lada.sim.libero import base_suite

    suite, rest = key.split("/", 1)
    return f"{base_suite(suite)}/{rest}"


def paired_block(perturbed: Mapping[str, int], unperturbed: Mapping[str, int], where: str,
                 base: Callable[[str], str] = base_key) -> dict[str, Any]:
    """The unperturbed outcomes of the perturbed episodes (by base key) and perturbed − unperturbed
    in points with Newcombe's paired interval. An episode with no unperturbed partner is an error
    naming it: the drop would silently cover fewer episodes than the cell."""
    from lada.stats import paired_difference, wilson_interval

    pert = {base(k): int(v) for k, v in perturbed.items()}
    missing = sorted(set(pert) - set(unperturbed))
    if missing:
        raise ValueError(f"{where}: no unperturbed episode for {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                         f"(the unperturbed evaluation must run every task and init state the perturbed one does)")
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


def family_tasks(family: Mapping[str, str], suites: list[str], task_ids: Mapping[str, list[int]]) -> list:
    """The TaskSpecs a family evaluates: Table 1's task ids (keyed by base suite) in its suites."""
    from lada.sim.base import get_suite

    return [t for s, b in zip(family_suites(family, suites), suites) for t in get_suite(s) if t.task_id in task_ids[b]]


def family_inits(tasks: list, trials: int | None) -> list[int]:
    """Init states 0..trials-1, or every init state all of ``tasks`` have (trials null)."""
    return list(range(int(trials))) if trials else list(range(min(t.num_inits for t in tasks)))


def family_experts(family: Mapping[str, str], suites: list[str], task_ids: Mapping[str, list[int]],
                    inits: list[int], workers: int) -> dict[str, Any]:
    """The scripted experts on a family's episodes, keyed by base suite: a visual family leaves the
    physics alone (tests/test_perturb.py), so its experts run the base scenes; a LIBERO-PRO family
    runs its own suites."""
    return _expert_block(suites if "perturb" in family else family_suites(family, suites), task_ids, inits,
                         workers, suites)


def measure_families(families: Mapping[str, Mapping[str, str]], suites: list[str], task_ids: Mapping[str, list[int]],
                     section: Mapping[str, Any], ckpt: Any, out: Path, run: Any, trials: int | None, workers: int,
                     params: dict[str, Any], reference: Mapping[str, int], ref_name: str,
                     base: Callable[[str], str], experts: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Each family in turn: the checkpoint on its suites (``out/<family>/episodes.parquet``), its
    pairing with ``reference`` (``base`` maps a perturbed episode key to its unperturbed one) and
    the experts on the same perturbed episodes -> {family: block}. ``experts``: {family: expert
    block} already measured (``lada experts_robustness``, shared by every variant); else they run here."""
    from pipeline.stages.evaluate import run_evaluations

    blocks: dict[str, Any] = {}
    for name, fam in families.items():
        chosen = family_suites(fam, suites)
        tasks = family_tasks(fam, suites, task_ids)
        fam_section = dict(section)
        if "perturb" in fam:
            fam_section["protocol"] = {**dict(section.get("protocol") or {}), "perturb": [fam["perturb"]]}
        summary = run_evaluations({name: (ckpt, tasks, out / name)}, fam_section, run, trials, workers, params)[name]
        expert = (experts[name] if experts is not None else
                  family_experts(fam, suites, task_ids, family_inits(tasks, trials), workers))
        blocks[name] = {"spec": dict(fam), "suites": chosen, "overall": summary["overall"],
                        "per_suite": summary["per_suite"], "episodes": summary["episodes"],
                        **paired_block(summary["episodes"], reference, f"{name} ({ref_name})", base),
                        "expert": expert}
        typer.echo(f"{name}: {summary['overall']['successes']}/{summary['overall']['episodes']} "
                   f"(unperturbed {blocks[name]['unperturbed']['successes']}), expert "
                   f"{expert['successes']}/{expert['episodes']}")
    return blocks


EXPERTS_JSON = Path("reports/metrics/experts_robustness.json")


def _robustness_setup(params: Mapping[str, Any], variant: str | None = None) -> tuple[dict[str, dict[str, str]], list[str], dict[str, list[int]],
                                                          int | None, dict[str, Any]]:
    """params ``robustness`` and ``eval.libero`` -> (families, suites, task ids, trials, section),
    checked; BadParameter names the key."""
    from lada.sim.base import get_suite

    from pipeline.stages.evaluate import eval_section

    r = dict(params.get("robustness") or {})
    section = eval_section(params, "libero", variant)       # a copy already
    try:
        families = parse_families(r.get("families"))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    suites = list(section.get("suites") or [])
    tasks_param = section.get("tasks")              # {suite: [ids]}, or null: every task (the paper's)
    task_ids = ({s: [t.task_id for t in get_suite(s)] for s in suites} if tasks_param is None
                else {s: list(v) for s, v in dict(tasks_param).items()})
    if not suites or not all(s in task_ids for s in suites):
        raise typer.BadParameter("params eval.libero.suites and eval.libero.tasks must name Table 1's tasks "
                                 "(one list of task ids per suite, or null for all)")
    return families, suites, task_ids, r.get("trials"), section


def read_experts(path: Path, families: Mapping[str, Mapping[str, str]], suites: list[str],
                 task_ids: Mapping[str, list[int]], trials: int | None) -> dict[str, Any]:
    """The expert blocks of ``lada experts_robustness`` for these families, episodes and init
    states -> {family: block}. ValueError names the file and what differs: experts measured on
    other episodes would sit beside a row they do not describe."""
    if not Path(path).is_file():
        raise ValueError(f"experts not found: {path} (run `lada experts_robustness`, the experts_robustness stage)")
    m = json.loads(Path(path).read_text())
    want = {"suites": suites, "tasks": {s: list(task_ids[s]) for s in suites}, "trials_per_task": trials}
    for key, value in want.items():
        if m.get(key) != value:
            raise ValueError(f"{path}: {key} {m.get(key)!r}, but params give {value!r} (rerun `lada experts_robustness`)")
    got = m.get("families") or {}
    out = {}
    for name, fam in families.items():
        block = got.get(name)
        if not isinstance(block, Mapping) or block.get("spec") != dict(fam) or "expert" not in block:
            raise ValueError(f"{path}: family {name} ({dict(fam)}) not measured "
                             f"(it has {sorted(got)}; rerun `lada experts_robustness`)")
        out[name] = block["expert"]
    return out


def experts_robustness(
    out: Path = typer.Option(EXPERTS_JSON, help="the experts' outcomes per family (read by eval_robustness)"),
) -> None:
    """The scripted experts on Table R's episodes, once for every variant: each family of params
    ``robustness`` on Table 1's tasks (``eval.libero``) and init states. Every ``eval_robustness@V``
    reads them (the experts act on simulator state, so they do not depend on the variant)."""
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import provenance

    params = load_params()
    families, suites, task_ids, trials, section = _robustness_setup(params)
    workers = int(section.get("workers") or 1)
    with tracking.stage_run("experts_robustness", None, params, keys=["profile", "robustness", "eval.libero"]) as run:
        blocks = {}
        for name, fam in families.items():
            inits = family_inits(family_tasks(fam, suites, task_ids), trials)
            expert = family_experts(fam, suites, task_ids, inits, workers)
            blocks[name] = {"spec": dict(fam), "suites": family_suites(fam, suites), "expert": expert}
            typer.echo(f"{name}: expert {expert['successes']}/{expert['episodes']}")
        result = {"benchmark": "robustness_experts", **provenance(params), "suites": suites,
                  "tasks": {s: list(task_ids[s]) for s in suites}, "trials_per_task": trials,
                  "family_order": list(blocks), "families": blocks}
        run.log_metrics_json(out, result)


def eval_robustness(
    variant: str = typer.Option(..., help="variant whose LIBERO fine-tune (Table 1's) is perturbed"),
    checkpoint: Optional[Path] = typer.Option(None, help="default models/finetune/<variant>-libero/model.pt"),
    unperturbed: Optional[Path] = typer.Option(None, help="its unperturbed evaluation (default "
                                               "reports/metrics/eval_libero@<variant>.json)"),
    experts: Path = typer.Option(EXPERTS_JSON, help="the experts on the same episodes (`lada experts_robustness`)"),
    out: Path = typer.Option(Path("data/eval/robustness"), help="episode records folder (<out>/<variant>/<family>)"),
    metrics: Optional[Path] = typer.Option(None, help="default reports/metrics/eval_robustness@<variant>.json"),
) -> None:
    """Success under each perturbation family, its paired drop, and the experts' success beside it."""
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import check_request, provenance

    params = load_params()
    families, suites, task_ids, trials, section = _robustness_setup(params, variant)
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
    try:
        expert_blocks = read_experts(experts, families, suites, task_ids, trials)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    with tracking.stage_run("eval_robustness", variant, params, keys=["profile", "robustness"]) as run:
        blocks = measure_families(families, suites, task_ids, section, ckpt, out / variant, run, trials, workers,
                                  params, reference, str(ref_path), base_key, expert_blocks)
        result = {"benchmark": "robustness", "variant": variant, "checkpoint": str(ckpt), **provenance(params),
                  "unperturbed_source": str(ref_path), "experts_source": str(experts), "suites": suites, "tasks": task_ids,
                  "trials_per_task": trials, "family_order": list(blocks), "families": blocks}
        run.log_metrics_json(metrics or Path("reports/metrics") / f"eval_robustness@{variant}.json", result)


def eval_twin(
    variant: str = typer.Option(..., help="variant whose twin fine-tune (models/finetune/<variant>-twin) is evaluated"),
    checkpoint: Optional[Path] = typer.Option(None, help="default models/finetune/<variant>-twin/model.pt"),
    out: Path = typer.Option(Path("data/eval/twin"), help="episode records folder (<out>/<variant>/<family>)"),
    metrics: Optional[Path] = typer.Option(None, help="default reports/metrics/eval_twin@<variant>.json"),
) -> None:
    """The real-robot experiment's twin: the nominal scene, then each variation family of params
    ``twin`` paired with the nominal episodes of the same init index, the experts beside them."""
    from lada.sim.base import get_suite
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.stages.evaluate import check_request, eval_section, provenance, run_evaluations

    params = load_params()
    t = dict(params.get("twin") or {})
    suite, trials = t.get("suite"), t.get("trials")
    try:
        families = parse_families(t.get("families"), TWIN_FAMILY_KINDS, "twin.families")
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    # MimicGen's evaluation section (workers, envs), with the twin's protocol overrides on top
    section = eval_section(params, "mimicgen", variant)
    section["protocol"] = {**dict(section.get("protocol") or {}), **dict(t.get("protocol") or {})}
    workers = int(section.get("workers") or 1)
    for fam in [{"suite": suite}, *families.values()]:
        s = family_suites(fam, [suite])
        check_request("mimicgen", variant, s, {x: [0] for x in s}, trials, workers, params, None)
    ckpt = checkpoint or Path("models/finetune") / f"{variant}-twin" / "model.pt"
    with tracking.stage_run("eval_twin", variant, params, keys=["profile", "twin"]) as run:
        nominal = run_evaluations({"nominal": (ckpt, get_suite(suite), out / variant / "nominal")}, section, run,
                                  trials, workers, params)["nominal"]
        typer.echo(f"nominal: {nominal['overall']['successes']}/{nominal['overall']['episodes']}")
        to_nominal = lambda key: f"{suite}/{key.split('/', 1)[1]}"       # CubeInBox_pose/0/3 -> CubeInBox/0/3
        blocks = measure_families(families, [suite], {suite: [0]}, section, ckpt, out / variant, run, trials, workers,
                                  params, nominal["episodes"], "the nominal episodes", to_nominal)
        result = {"benchmark": "twin", "variant": variant, "checkpoint": str(ckpt), **provenance(params),
                  "suite": suite, "trials_per_task": trials, "nominal": nominal["overall"],
                  "nominal_episodes": nominal["episodes"], "family_order": list(blocks), "families": blocks}
        run.log_metrics_json(metrics or Path("reports/metrics") / f"eval_twin@{variant}.json", result)


COMMANDS = {"experts_robustness": experts_robustness, "eval_robustness": eval_robustness, "eval_twin": eval_twin}
