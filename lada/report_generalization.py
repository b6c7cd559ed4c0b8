"""The generalization study (paper §4.3, LIBERO-Goal): its figure and its Markdown table.

Reads ``eval_generalization@<variant>`` summaries (pipeline/stages/studies.py):
``settings: {"cross_task"|"similar_task": {bar: {successes, episodes, ..., "outcomes": {key: 0|1}}}}``
where a bar is a training-data ratio ("0", "20", "50", "100") or "control", with ``reading`` (what
"ratio" means in this run) and ``models`` (bar -> the fine-tune it rolled out). Every bar of every
variant is rolled out on the same init states, so LaDA and CLIP-RT* pair episode by episode; the
"avg" group pools the four ratios, as the paper averages them. The paper's stated numbers (the
cross-task "push" averages) are drawn as dashed lines labelled "reported".
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from lada import reported as R
from lada import variants as V
from lada.fileio import atomic_write
from lada.report import DASH, Rate, _bars, _by_variant, _figure, _save, pooled, rate_from_block
from lada.stats import paired_difference

SETTINGS = (("cross_task", "cross-task"), ("similar_task", "similar-task"))
REFERENCE, BASELINE = V.REFERENCE_VARIANT, V.BASELINE_VARIANT


def _ratios() -> list[str]:
    return [str(r) for r in R.GENERALIZATION_RATIOS]


def _rates(found: Mapping[str, Any], variant: str, setting: str, bars: Sequence[str]) -> list[Rate | None]:
    blocks = (found.get(variant) or {}).get("settings", {}).get(setting, {})
    return [rate_from_block(blocks.get(b), f"generalization {variant} {setting} {b}") for b in bars]


def _episodes(found: Mapping[str, Any], variant: str, setting: str, bars: Sequence[str]) -> dict[str, int] | None:
    """The bars' episodes as one dict (keys prefixed by the bar), or None where a bar has none."""
    blocks = (found.get(variant) or {}).get("settings", {}).get(setting, {})
    out: dict[str, int] = {}
    for b in bars:
        eps = (blocks.get(b) or {}).get("outcomes")
        if not eps:
            return None
        out.update({f"{b}/{k}": int(v) for k, v in eps.items()})
    return out


def _paired(found: Mapping[str, Any], setting: str, bars: Sequence[str]) -> str:
    a, b = _episodes(found, REFERENCE, setting, bars), _episodes(found, BASELINE, setting, bars)
    if a is None or b is None:
        return DASH
    d = paired_difference(a, b)
    return f"{d.diff:+.1f} [{d.lo:+.1f}, {d.hi:+.1f}] (n={d.n})" if d.n else DASH


def plot_generalization(metrics: Sequence[Mapping[str, Any]], path: str | os.PathLike[str],
                        variants: Sequence[str] = (REFERENCE, BASELINE)) -> Path:
    """Success per training-data ratio, their average and the control bar, per setting and variant
    (k/n and Wilson 95 % on every bar), LaDA − CLIP-RT* paired over the ratios in each title, and the
    paper's stated cross-task averages as dashed lines (reported)."""
    found = _by_variant(metrics, "generalization")
    ratios = _ratios()
    groups = [f"{r}%" for r in ratios] + ["avg", "control"]
    fig, axes = _figure(2)
    for ax, (setting, title) in zip(axes, SETTINGS):
        series = {}
        for v in variants:
            rates = _rates(found, v, setting, ratios)
            series[f"{V.label(v)} (measured)"] = rates + [pooled(rates)] + _rates(found, v, setting, ["control"])
        _bars(ax, groups, series)
        if all(r is None for rates in series.values() for r in rates):
            ax.text(0.5, 0.5, f"{DASH} not measured", transform=ax.transAxes, ha="center", fontsize=10)
        if setting == "cross_task":
            for v, val in R.GENERALIZATION["cross_task_push"].items():
                ax.axhline(val, ls="--", lw=1, color="k" if v == REFERENCE else "grey",
                           label=f"{V.label(v)} reported: {val:g}% (push, avg over ratios)")
        ax.set_title(f"LIBERO-Goal {title}\n{V.label(REFERENCE)} − {V.label(BASELINE)}, paired over the ratios: "
                     f"{_paired(found, setting, ratios)} pp", fontsize=8)
        ax.legend(fontsize=7, loc="upper left")
    reading = next((m.get("reading") for m in found.values() if m.get("reading")), "")
    fig.suptitle(f"ratio: {reading}" if reading else f"{DASH} no generalization measurement yet", fontsize=8)
    return _save(fig, path)


def generalization_markdown(metrics: Sequence[Mapping[str, Any]],
                            variants: Sequence[str] = (REFERENCE, BASELINE)) -> str:
    """The study as a Markdown table: one row per setting and bar, k/n (%, Wilson 95 %) per variant,
    LaDA − CLIP-RT* paired on the same episodes; the reading of "ratio" and the fine-tune of each
    bar above it, the paper's stated numbers below it (reported)."""
    found = _by_variant(metrics, "generalization")
    ratios = _ratios()
    any_m = next(iter(found.values()), {})
    lines = ["# Generalization (LIBERO-Goal, paper §4.3): measured, small-scale", ""]
    if any_m.get("reading"):
        lines.append(f"Ratio, as implemented: {any_m['reading']}.")
    if any_m.get("models"):
        lines.append("Bars and the fine-tunes they roll out: "
                     + ", ".join(f"{b} → `{m}`" for b, m in any_m["models"].items()) + ".")
    instr = any_m.get("instructions") or {}
    for setting, title in SETTINGS:
        if instr.get(setting):
            lines.append(f"{title.capitalize()} instruction(s), never trained on: "
                         + "; ".join(f"“{i}”" for i in instr[setting]) + ".")
    lines += ["", "| setting | bar | " + " | ".join(V.label(v) for v in variants)
              + f" | {V.label(REFERENCE)} − {V.label(BASELINE)} (pp, paired) |",
              "|---|---|" + "--:|" * len(variants) + "--:|"]

    def cell(r: Rate | None) -> str:
        return DASH if r is None else f"{r.k}/{r.n} = {r.pct:.1f} % [{r.lo:.1f}, {r.hi:.1f}]"

    for setting, title in SETTINGS:
        for bars, name in [([r], f"{r} %") for r in ratios] + [(ratios, "avg over ratios"), (["control"], "control")]:
            cells = []
            for v in variants:
                rates = _rates(found, v, setting, bars)
                cells.append(cell(pooled(rates)))
            lines.append(f"| {title} | {name} | " + " | ".join(cells) + f" | {_paired(found, setting, bars)} |")
    lines += ["", "Reported (the paper's text; averages over the four ratios, 1,000 rollouts and 20 seeds each): "
              + ", ".join(f"{V.label(v)} {val:g} % on the cross-task “push” instruction"
                          for v, val in R.GENERALIZATION["cross_task_push"].items()) + ".",
              "Intervals: Wilson 95 % per bar; Newcombe's paired 95 % for the differences (episodes only: "
              "one trained model per bar)."]
    return "\n".join(lines) + "\n"


def write_generalization(metrics: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str]) -> list[Path]:
    """``<out_dir>/tables/generalization.md`` and ``<out_dir>/figures/generalization.png``."""
    out = Path(out_dir)
    md = atomic_write(out / "tables" / "generalization.md", generalization_markdown(metrics))
    return [md, plot_generalization(metrics, out / "figures" / "generalization.png")]
