"""Tables (Markdown + LaTeX) and figures from our measured metrics and the paper's reported numbers.

Pure functions: metrics dicts in, text or PNG files out. Our rows and the paper's rows sit in one
table but never share a row: each row says where it comes from (``reported`` = the paper, or
``measured · <profile> · <commit> · <date>``). A measurement we do not have renders as "—" with a
note, never as 0.

Measured input: the eval summaries of :func:`lada.sim.rollout.evaluate` (``per_suite`` blocks of
``{"episodes", "successes", "success_rate" (0-1), "ci95": [lo, hi]}``) with the keys the eval stage
adds: ``benchmark`` ("libero" | "mimicgen" | "generalization" | "mimicgen_multitask"), ``variant``,
``profile``, ``commit``, ``dirty``, ``date``. Generalization summaries hold
``settings: {"cross_task"|"similar_task": {"<ratio %>": block}}``; multi-task ones
``modes: {"single"|"multi": {"Stack"|...: block}}``. Blocks may also be given as
``{"success_rate", "ci_low", "ci_high", "n"}``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lada import reported as R
from lada import variants as V
from lada.fileio import atomic_write
from lada.variants import ABLATION_VARIANTS, BASELINE_VARIANT, REFERENCE_VARIANT, VARIANT_NAMES  # noqa: F401
from lada.stats import PairedDiff, newcombe_paired_interval, paired_difference, wilson_interval  # noqa: F401
from lada.report_rows import DASH, MeasuredRow, Rate, _figure, _fmt_params, _md, _save, _source, pooled, rate_from_block  # noqa: F401
from lada.report_seeds import SEED_NOTE, seed_counts, seeded_rows, seeds_text

DEFAULT_VARIANTS = VARIANT_NAMES          # the registry's (lada.variants), in its order


def load_metrics(metrics_dir: str | os.PathLike[str], pattern: str = "**/*.json",
                 key: str | None = "benchmark") -> list[dict[str, Any]]:
    """Every JSON object under ``metrics_dir`` matching ``pattern`` that carries ``key`` (others are
    skipped; ``key=None``: every object, e.g. ``pretrain@*.json``), each with ``_file`` added."""
    out = []
    for p in sorted(Path(metrics_dir).glob(pattern)):
        try:
            d = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"metrics file {p} is not valid JSON: {e}") from None
        if isinstance(d, dict) and (key is None or key in d):
            out.append({**d, "_file": str(p)})
    return out


def _by_variant(metrics: Iterable[Mapping[str, Any]], benchmark: str) -> dict[str, Mapping[str, Any]]:
    found: dict[str, Mapping[str, Any]] = {}
    for m in metrics:
        if m.get("benchmark") == benchmark:
            v = str(m.get("variant", "?"))
            if v in found:
                raise ValueError(f"two {benchmark} summaries for variant {v}: {found[v].get('_file')} and {m.get('_file')}")
            found[v] = m
    return found


def measured_rows(metrics: Iterable[Mapping[str, Any]], benchmark: str, suites: Sequence[str],
                  variants: Sequence[str] = DEFAULT_VARIANTS) -> list[MeasuredRow]:
    """One row per variant (in ``variants`` order), pooled over its training seeds where it has
    several (:func:`lada.report_seeds.seeded_rows`); suites we have no block for are None."""
    return seeded_rows(metrics, benchmark, suites, variants)


# ---------------------------------------------------------------- rendering

def _md_cell(r: Rate | None) -> str:
    return DASH if r is None else f"{r.pct:.1f} ({r.lo:.1f}–{r.hi:.1f})"


PAIRED_HEAD = "LaDA − row (paired, pp)"
SEEDS_HEAD = "Per seed (Avg)"


def _paired_text(row: MeasuredRow) -> str:
    if row.variant == REFERENCE_VARIANT and row.episodes:
        return "reference"
    p = row.paired
    return DASH if p is None else f"{p.diff:+.1f} [{p.lo:+.1f}, {p.hi:+.1f}] (n={p.n})"


def _tex_escape(s: str) -> str:
    rep = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
           "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}
    s = "".join(rep.get(c, c) for c in s)
    return s.replace("π", r"$\pi$").replace("—", "---").replace("–", "--").replace("−", "$-$").replace("·", r"$\cdot$")


def _tex_cell(r: Rate | None) -> str:
    return "---" if r is None else f"{r.pct:.1f}\\,{{\\scriptsize({r.lo:.1f}--{r.hi:.1f})}}"


def _num(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


@dataclass(frozen=True)
class TableSpec:
    title: str
    label: str
    columns: tuple[str, ...]          # display names of the value columns
    suites: tuple[str, ...]           # the metrics keys behind them
    reported: tuple[R.ReportedRow, ...]
    benchmark: str
    with_params: bool = False
    decimals: int = 1                 # of the reported numbers, as the paper prints them
    wide: bool = False
    paired: bool = False              # a column: LaDA - row, paired over the same episodes


TABLES = {
    "libero": TableSpec("Table 1: LIBERO success rate (%)", "tab:libero_results", R.LIBERO_COLUMNS,
                        R.LIBERO_SUITES, R.LIBERO, "libero", with_params=True, paired=True),
    "mimicgen": TableSpec("Table 2: MimicGen success rate (%)", "tab:mimicgen_results", R.MIMICGEN_COLUMNS,
                          R.MIMICGEN_TASKS, R.MIMICGEN, "mimicgen", decimals=0, wide=True, paired=True),
    "ablation": TableSpec("Table 3: ablation of LaDA's components on LIBERO, success rate (%)",
                          "tab:ablation_libero", R.LIBERO_COLUMNS, R.LIBERO_SUITES, R.ABLATION, "libero",
                          paired=True),
}


def _notes(spec: TableSpec, rows: Sequence[MeasuredRow]) -> list[str]:
    notes = ["Measured cells: success rate % (Wilson 95% interval); Avg pools all episodes of the row's columns.",
             "Rows marked *reported* are the paper's published numbers (not re-measured here)."]
    ns = sorted({r.n for row in rows for r in row.values if r is not None})
    if ns:
        notes.append(f"Episodes per measured cell: {', '.join(map(str, ns))}.")
    if spec.paired:
        notes.append(f"{PAIRED_HEAD}: LaDA's success minus the row's on the episodes both were rolled out on "
                     "(same task and init state), percentage points, with Newcombe's paired 95% interval "
                     "(hybrid score, method 10); n = paired episodes.")
        unpaired = sorted({row.paired.unpaired for row in rows if row.paired is not None and row.paired.unpaired})
        if unpaired:
            notes.append(f"Episodes without a partner in the other variant (left out of the paired column): "
                         f"{', '.join(map(str, unpaired))}.")
    reads = {row.model: row.inputs for row in rows if row.inputs}
    if reads:   # the paper's LaDA reads (V_t, L_t): the agentview frame and the instruction
        notes.append("Observations each measured policy read besides the instruction: " + "; ".join(
            f"{m}: {', '.join(i)}" for m, i in reads.items()) + " (image = agentview; the paper's LaDA and "
            "CLIP-RT as published read the agentview frame only, MimicGen's protocol gives wrist_image and "
            "state too; here CLIP-RT* reads what LaDA reads, so the two differ in the method alone).")
    counts = seed_counts(rows)
    if any(n > 1 for n in counts):
        notes.append(SEED_NOTE.format(seeds=", ".join(map(str, counts))))
    if any(r is None for row in rows for r in row.values):
        notes.append(f"{DASH} = not measured (no evaluation result for that variant/column); never read it as 0.")
    return notes


def _extra_heads(spec: TableSpec, rows: Sequence[MeasuredRow]) -> list[str]:
    """The columns after Avg: the paired difference, and Per seed where a row has several seeds."""
    return [*([PAIRED_HEAD] if spec.paired else []), *([SEEDS_HEAD] if any(r.per_seed for r in rows) else [])]


def _extra_cells(spec: TableSpec, rows: Sequence[MeasuredRow], m: MeasuredRow) -> list[str]:
    return [*([_paired_text(m)] if spec.paired else []), *([seeds_text(m)] if any(r.per_seed for r in rows) else [])]


def render_markdown(spec: TableSpec, rows: Sequence[MeasuredRow]) -> str:
    extra = _extra_heads(spec, rows)
    head = ["Model", "Source", *(["Params"] if spec.with_params else []), *spec.columns, "Avg", *extra]
    lines = [f"### {spec.title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join([":--", ":--", *([":-:"] if spec.with_params else [])]
                            + ["--:"] * (len(spec.columns) + 1 + len(extra))) + "|"]
    for r in spec.reported:
        cells = [_md(r.model), "reported", *([r.params or "/"] if spec.with_params else []),
                 *(_num(v, spec.decimals) for v in r.values), _num(r.avg, spec.decimals), *([""] * len(extra))]
        lines.append("| " + " | ".join(cells) + " |")
    for m in rows:
        cells = [f"**{_md(m.model)}** (ours)", _md(m.source), *([m.params or DASH] if spec.with_params else []),
                 *(_md_cell(v) for v in m.values), _md_cell(m.avg), *_extra_cells(spec, rows, m)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {n}" for n in _notes(spec, rows)]
    return "\n".join(lines) + "\n"


def render_latex(spec: TableSpec, rows: Sequence[MeasuredRow]) -> str:
    """A ``table`` (``table*`` when wide) with booktabs rules: reported block, then measured block."""
    env = "table*" if spec.wide else "table"
    extra = _extra_heads(spec, rows)
    ncols = 2 + int(spec.with_params) + len(spec.columns) + 1 + len(extra)
    colspec = "ll" + ("c" if spec.with_params else "") + "c" * (len(spec.columns) + 1 + len(extra))
    head = ["Model", "Source", *(["Params"] if spec.with_params else []), *spec.columns, "Avg", *extra]
    out = [f"\\begin{{{env}}}[t]", "\\centering", f"\\caption{{{_tex_escape(spec.title)}}}",
           f"\\label{{{spec.label}}}", "\\small", "\\setlength{\\tabcolsep}{3pt}",
           f"\\begin{{tabular}}{{{colspec}}}", "\\toprule",
           " & ".join(f"\\textbf{{{_tex_escape(h)}}}" for h in head) + " \\\\", "\\midrule"]
    for r in spec.reported:
        cells = [_tex_escape(r.model), "reported", *([_tex_escape(r.params or "/")] if spec.with_params else []),
                 *(_num(v, spec.decimals) for v in r.values), _num(r.avg, spec.decimals), *([""] * len(extra))]
        out.append(" & ".join(cells) + " \\\\")
    out.append("\\midrule")
    for m in rows:
        cells = [f"\\textbf{{{_tex_escape(m.model)}}} (ours)", f"{{\\scriptsize {_tex_escape(m.source)}}}",
                 *([_tex_escape(m.params or DASH)] if spec.with_params else []),
                 *(_tex_cell(v) for v in m.values), _tex_cell(m.avg),
                 *(f"{{\\scriptsize {_tex_escape(c)}}}" for c in _extra_cells(spec, rows, m))]
        out.append(" & ".join(cells) + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}",
            f"\\par\\smallskip\\parbox{{0.95\\linewidth}}{{\\footnotesize {' '.join(_tex_escape(n.replace('*', '')) for n in _notes(spec, rows))}}}",
            f"\\end{{{env}}}"]
    assert all(line.count("&") == ncols - 1 for line in out if line.endswith("\\\\"))
    return "\n".join(out) + "\n"


def build_tables(metrics: Sequence[Mapping[str, Any]], variants: Sequence[str] = DEFAULT_VARIANTS,
                 table_variants: Mapping[str, Sequence[str]] | None = None) -> dict[str, tuple[str, str]]:
    """``{"libero"|"mimicgen"|"ablation": (markdown, latex)}``. ``table_variants``: the measured
    rows of one table where they differ from ``variants`` (the default profile evaluates only
    LaDA and CLIP-RT* on MimicGen, the rows the paper's Table 2 reports)."""
    out = {}
    for name, spec in TABLES.items():
        vs = (table_variants or {}).get(name) or (ABLATION_VARIANTS if name == "ablation" else variants)
        rows = measured_rows(metrics, spec.benchmark, spec.suites, vs)
        if name == "ablation":
            rows = [r for r in rows if r.variant in ABLATION_VARIANTS]
        out[name] = (render_markdown(spec, rows), render_latex(spec, rows))
    return out


def write_tables(metrics: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str],
                 variants: Sequence[str] = DEFAULT_VARIANTS,
                 table_variants: Mapping[str, Sequence[str]] | None = None) -> list[Path]:
    """``<out_dir>/tables/{libero,mimicgen,ablation}.{md,tex}``; returns the paths written."""
    paths = []
    for name, (md, tex) in build_tables(metrics, variants, table_variants).items():
        for ext, text in (("md", md), ("tex", tex)):
            p = Path(out_dir) / "tables" / f"{name}.{ext}"
            atomic_write(p, text)
            paths.append(p)
    return paths


# ---------------------------------------------------------------- figures

def _bars(ax: Any, groups: Sequence[str], series: Mapping[str, Sequence[Rate | None]]) -> None:
    """Grouped bars with Wilson error bars; a missing rate is an empty slot marked "—"."""
    x = np.arange(len(groups))
    w = 0.8 / max(len(series), 1)
    for i, (label, rates) in enumerate(series.items()):
        pos = x - 0.4 + w * (i + 0.5)
        have = np.array([r is not None for r in rates])
        pct = np.array([r.pct if r else 0.0 for r in rates])
        err = np.array([[r.pct - r.lo, r.hi - r.pct] if r else [0.0, 0.0] for r in rates]).T.reshape(2, -1)
        ax.bar(pos[have], pct[have], w, yerr=err[:, have], capsize=3, label=label)
        for p, r in zip(pos, rates):          # every bar states its episodes: k/n under the bar top
            ax.text(p, 1, DASH if r is None else f"{r.k}/{r.n}", ha="center", va="bottom",
                    fontsize=6 if r is not None else 9, rotation=90 if r is not None else 0)
    ax.set_xticks(x, groups)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ns = sorted({r.n for rates in series.values() for r in rates if r is not None})
    if ns:
        ax.set_xlabel(f"episodes per bar: {', '.join(map(str, ns))} (k/n on each bar; whiskers: Wilson 95%)",
                      fontsize=7)


def plot_mimicgen_multitask(metrics: Sequence[Mapping[str, Any]], path: str | os.PathLike[str],
                            variants: Sequence[str] = (BASELINE_VARIANT, REFERENCE_VARIANT)) -> Path:
    """Single- vs multi-task success on Stack, StackThree, Threading (the paper states no numbers)."""
    found = _by_variant(metrics, "mimicgen_multitask")
    tasks = list(R.MIMICGEN_MULTITASK_TASKS)
    fig, axes = _figure(1, width=6.0)
    series = {}
    for v in variants:
        for mode in ("single", "multi"):
            blocks = (found.get(v) or {}).get("modes", {}).get(mode, {})
            rates = [rate_from_block(blocks.get(t), f"multitask {v} {mode} {t}") for t in tasks]
            series[f"{V.label(v)} {mode}-task"] = rates + [pooled(rates)]
    _bars(axes[0], tasks + ["avg"], series)
    if all(r is None for rates in series.values() for r in rates):
        axes[0].text(0.5, 0.5, f"{DASH} not measured", transform=axes[0].transAxes, ha="center", fontsize=10)
    axes[0].set_title("MimicGen single- vs multi-task (measured; the paper gives no numbers)", fontsize=9)
    axes[0].legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def read_curve(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A curve CSV (header ``step,<metric>...``; empty cell = not logged at that step) -> column arrays."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0][:1] != ["step"]:
        raise ValueError(f"curve file {path} must start with a header whose first column is 'step'")
    body = np.array([[float(c) if c else math.nan for c in r] for r in rows[1:]], dtype=float).reshape(-1, len(rows[0]))
    return {name: body[:, i] for i, name in enumerate(rows[0])}


# The curves worth a panel, per training stage, in reading order (fnmatch patterns over the curve
# CSVs' columns; a pattern nothing matches is skipped): the objective's terms and their adaptive
# weights, then the held-out diagnostics.
CURVE_PANELS = {
    "pretrain": ["loss", "L_a", "L_m", "L_IL", "L_CL", "w_CL", "w_IL", "heldout.*excess*",
                 "heldout.retrieval_accuracy", "heldout.balanced_accuracy.*"],
    "finetune": ["loss", "L1", "heldout.l1_ratio", "heldout.gripper_accuracy", "lr"],
}


def curve_panels(curves: Mapping[str, Mapping[str, np.ndarray]], stage: str | None) -> list[str]:
    """The metric columns :func:`plot_curves` draws for ``stage`` (every column when unknown)."""
    import fnmatch
    have = sorted({k for c in curves.values() for k in c} - {"step"})
    if stage not in CURVE_PANELS:
        return have
    out: list[str] = []
    for pattern in CURVE_PANELS[stage]:
        out += [k for k in have if fnmatch.fnmatchcase(k, pattern) and k not in out]
    return out or have


def plot_curves(curves: Mapping[str, Mapping[str, np.ndarray]], path: str | os.PathLike[str],
                metrics: Sequence[str] | None = None, stage: str | None = None, ncols: int = 4) -> Path:
    """One panel per metric in a grid of ``ncols`` columns, one line per run. ``curves``: run name ->
    :func:`read_curve` output; ``metrics`` default: :func:`curve_panels` of ``stage``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(metrics) if metrics else curve_panels(curves, stage)
    if not names:
        raise ValueError("no curves to plot (no metric columns in any curve file)")
    ncols = max(1, min(ncols, len(names)))
    nrows = -(-len(names) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 2.8 * nrows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        for run, c in sorted(curves.items()):
            if name in c:
                ok = ~np.isnan(c[name])
                ax.plot(c["step"][ok], c[name][ok], label=run.split("@")[-1], lw=1,
                        marker="." if ok.sum() <= 12 else None)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return _save(fig, path)


def plot_tsne(points: np.ndarray, labels: Sequence[Any], path: str | os.PathLike[str], title: str = "") -> Path:
    """Scatter of 2-D points ``(N, 2)`` coloured by ``labels`` ``(N,)``."""
    return plot_tsne_panels({title: (points, labels)}, path)


def plot_tsne_panels(panels: Mapping[str, tuple[np.ndarray, Sequence[Any]]], path: str | os.PathLike[str]) -> Path:
    """Several t-SNE panels side by side (the paper's (a) without / (b) with LaDA, (c) translation, (d) rotation)."""
    fig, axes = _figure(len(panels), width=3.8, height=3.8)
    for ax, (title, (pts, labels)) in zip(axes, panels.items()):
        pts, labels = np.asarray(pts, float), np.asarray(labels)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) != len(labels):
            raise ValueError(f"t-SNE panel {title!r}: points must be (N, 2) with N labels, got {pts.shape} and {len(labels)}")
        for lab in np.unique(labels):
            sel = labels == lab
            ax.scatter(pts[sel, 0], pts[sel, 1], s=4, label=str(lab))
        ax.set_title(title, fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
        if len(np.unique(labels)) <= 12:
            ax.legend(fontsize=6, markerscale=2)
    return _save(fig, path)
