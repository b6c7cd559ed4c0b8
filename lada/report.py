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
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lada import reported as R
from lada import variants as V
from lada.fileio import atomic_write
from lada.variants import ABLATION_VARIANTS, BASELINE_VARIANT, REFERENCE_VARIANT, VARIANT_NAMES  # noqa: F401
from lada.stats import PairedDiff, newcombe_paired_interval, paired_difference, wilson_interval  # noqa: F401

DASH = "—"
DEFAULT_VARIANTS = VARIANT_NAMES          # the registry's (lada.variants), in its order


@dataclass(frozen=True)
class Rate:
    """A measured success rate: k of n, in % with its Wilson 95% interval."""

    k: int
    n: int
    pct: float
    lo: float
    hi: float

    @classmethod
    def of(cls, k: int, n: int) -> "Rate":
        lo, hi = wilson_interval(k, n)
        return cls(int(k), int(n), 100.0 * k / n if n else 0.0, 100.0 * float(lo), 100.0 * float(hi))


def rate_from_block(block: Mapping[str, Any] | None, where: str = "") -> Rate | None:
    """A summary block (evaluator's or ``ci_low/ci_high/n`` form) -> :class:`Rate`; None if absent."""
    if not block:
        return None
    try:
        n = int(block.get("episodes", block.get("n")))
        k = int(block["successes"]) if "successes" in block else int(round(float(block["success_rate"]) * n))
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"metrics block {where or block!r} needs episodes|n and successes|success_rate") from None
    if not 0 <= k <= n:
        raise ValueError(f"metrics block {where}: successes {k} outside [0, {n}]")
    return Rate.of(k, n) if n else None


def pooled(rates: Sequence[Rate | None]) -> Rate | None:
    """All-episodes rate over columns (the paper's Avg when every column has the same n); None if any is missing."""
    if not rates or any(r is None for r in rates):
        return None
    return Rate.of(sum(r.k for r in rates), sum(r.n for r in rates))


def load_metrics(metrics_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every ``*.json`` under ``metrics_dir`` that carries a ``benchmark`` key (others are skipped)."""
    out = []
    for p in sorted(Path(metrics_dir).glob("**/*.json")):
        try:
            d = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"metrics file {p} is not valid JSON: {e}") from None
        if isinstance(d, dict) and "benchmark" in d:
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


@dataclass(frozen=True)
class MeasuredRow:
    variant: str
    model: str
    source: str                      # "measured · <profile> · <commit> · <date>"
    values: tuple[Rate | None, ...]
    avg: Rate | None
    params: str | None = None
    episodes: Mapping[str, int] | None = None      # episode key -> 0|1 over the row's columns
    paired: PairedDiff | None = None               # LaDA - this row, on the same episodes
    inputs: tuple[str, ...] | None = None          # what the policy read besides the instruction


def _source(m: Mapping[str, Any] | None) -> str:
    if m is None:
        return "measured · not run"
    commit = str(m.get("commit") or "unknown")[:7] + ("+dirty" if m.get("dirty") else "")
    return " · ".join(["measured", str(m.get("profile") or "unknown profile"), commit, str(m.get("date") or "undated")[:10]])


def _fmt_params(n: Any) -> str | None:
    if not isinstance(n, (int, float)) or n <= 0:
        return None
    for unit, div in (("B", 1e9), ("M", 1e6), ("K", 1e3)):
        if n >= div:
            return f"{n / div:.1f}{unit}"
    return str(int(n))


def measured_rows(metrics: Iterable[Mapping[str, Any]], benchmark: str, suites: Sequence[str],
                  variants: Sequence[str] = DEFAULT_VARIANTS) -> list[MeasuredRow]:
    """One row per variant (in ``variants`` order); suites we have no block for are None."""
    found = _by_variant(metrics, benchmark)
    rows = []
    for v in [*variants, *sorted(set(found) - set(variants))]:
        m = found.get(v)
        per = (m or {}).get("per_suite", (m or {}).get("suite", {}))
        vals = tuple(rate_from_block(per.get(s), f"{(m or {}).get('_file', benchmark)}:{s}") for s in suites)
        eps = {k: int(x) for k, x in ((m or {}).get("episodes") or {}).items() if k.split("/")[0] in suites}
        inputs = (m or {}).get("policy_inputs")
        rows.append(MeasuredRow(v, V.label(v), _source(m), vals, pooled(vals),
                                _fmt_params((m or {}).get("n_params")), eps or None,
                                inputs=tuple(inputs) if inputs else None))
    return with_paired(rows)


def with_paired(rows: Sequence[MeasuredRow], reference: str = REFERENCE_VARIANT) -> list[MeasuredRow]:
    """Each row but the reference's gains ``paired``: reference - row on their common episodes."""
    ref = next((r for r in rows if r.variant == reference and r.episodes), None)
    out = []
    for r in rows:
        if ref is not None and r.variant != reference and r.episodes:
            r = dataclasses.replace(r, paired=paired_difference(ref.episodes, r.episodes))
        out.append(r)
    return out


# ---------------------------------------------------------------- rendering

def _md(s: str) -> str:
    """Escape what GitHub Markdown would read as emphasis or a column break ("CLIP-RT*")."""
    return s.replace("\\", "\\\\").replace("*", "\\*").replace("_", "\\_").replace("|", "\\|")


def _md_cell(r: Rate | None) -> str:
    return DASH if r is None else f"{r.pct:.1f} ({r.lo:.1f}–{r.hi:.1f})"


PAIRED_HEAD = "LaDA − row (paired, pp)"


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
            f"{m}: {', '.join(i)}" for m, i in reads.items()) + " (image = agentview; the paper's LaDA reads "
            "the agentview frame only, MimicGen's protocol gives wrist_image and state too).")
    if any(r is None for row in rows for r in row.values):
        notes.append(f"{DASH} = not measured (no evaluation result for that variant/column); never read it as 0.")
    return notes


def render_markdown(spec: TableSpec, rows: Sequence[MeasuredRow]) -> str:
    extra = [PAIRED_HEAD] if spec.paired else []
    head = ["Model", "Source", *(["Params"] if spec.with_params else []), *spec.columns, "Avg", *extra]
    lines = [f"### {spec.title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join([":--", ":--", *([":-:"] if spec.with_params else [])]
                            + ["--:"] * (len(spec.columns) + 1 + len(extra))) + "|"]
    for r in spec.reported:
        cells = [_md(r.model), "reported", *([r.params or "/"] if spec.with_params else []),
                 *(_num(v, spec.decimals) for v in r.values), _num(r.avg, spec.decimals), *([""] if extra else [])]
        lines.append("| " + " | ".join(cells) + " |")
    for m in rows:
        cells = [f"**{_md(m.model)}** (ours)", _md(m.source), *([m.params or DASH] if spec.with_params else []),
                 *(_md_cell(v) for v in m.values), _md_cell(m.avg), *([_paired_text(m)] if extra else [])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {n}" for n in _notes(spec, rows)]
    return "\n".join(lines) + "\n"


def render_latex(spec: TableSpec, rows: Sequence[MeasuredRow]) -> str:
    """A ``table`` (``table*`` when wide) with booktabs rules: reported block, then measured block."""
    env = "table*" if spec.wide else "table"
    extra = [PAIRED_HEAD] if spec.paired else []
    ncols = 2 + int(spec.with_params) + len(spec.columns) + 1 + len(extra)
    colspec = "ll" + ("c" if spec.with_params else "") + "c" * (len(spec.columns) + 1 + len(extra))
    head = ["Model", "Source", *(["Params"] if spec.with_params else []), *spec.columns, "Avg", *extra]
    out = [f"\\begin{{{env}}}[t]", "\\centering", f"\\caption{{{_tex_escape(spec.title)}}}",
           f"\\label{{{spec.label}}}", "\\small", "\\setlength{\\tabcolsep}{3pt}",
           f"\\begin{{tabular}}{{{colspec}}}", "\\toprule",
           " & ".join(f"\\textbf{{{_tex_escape(h)}}}" for h in head) + " \\\\", "\\midrule"]
    for r in spec.reported:
        cells = [_tex_escape(r.model), "reported", *([_tex_escape(r.params or "/")] if spec.with_params else []),
                 *(_num(v, spec.decimals) for v in r.values), _num(r.avg, spec.decimals), *([""] if extra else [])]
        out.append(" & ".join(cells) + " \\\\")
    out.append("\\midrule")
    for m in rows:
        cells = [f"\\textbf{{{_tex_escape(m.model)}}} (ours)", f"{{\\scriptsize {_tex_escape(m.source)}}}",
                 *([_tex_escape(m.params or DASH)] if spec.with_params else []),
                 *(_tex_cell(v) for v in m.values), _tex_cell(m.avg),
                 *([f"{{\\scriptsize {_tex_escape(_paired_text(m))}}}"] if extra else [])]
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

def _save(fig: Any, path: str | os.PathLike[str]) -> Path:
    import io
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return atomic_write(path, buf.getvalue())


def _figure(ncols: int, width: float = 4.2, height: float = 3.4) -> tuple[Any, np.ndarray]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height), squeeze=False)
    return fig, axes[0]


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
