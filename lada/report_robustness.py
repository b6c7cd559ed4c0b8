"""The robustness tables (``reports/tables/robustness.{md,tex}``): Table R from the
``eval_robustness@<variant>`` summaries (``benchmark: robustness``) and Table R2, the real-robot
twin, from the ``eval_twin@<variant>`` ones (``benchmark: twin``); pipeline/stages/robustness.py
writes both.

One row per variant, two columns per perturbation family: the success rate under it (Wilson 95%
interval) and perturbed − unperturbed on the same episodes (same task and init index, Newcombe's
paired interval), then one row of the scripted experts on the same perturbed episodes, so a
reader sees whether the perturbed task stays solvable. Table R2 also has the nominal scene's
column. Everything here is measured by this project; the paper reports no such table (its
real-robot experiment, §4.4, reports no numbers).
"""

from __future__ import annotations

import os
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Mapping, Sequence, Union

from lada.fileio import atomic_write
from lada.report import DASH, Rate, _by_variant, _md, _md_cell, _source, _tex_cell, _tex_escape, rate_from_block
from lada.variants import get_variant

EXPERT = "Scripted expert"
Cell = Union[Rate, None, str]      # a rate (None: absent) or text: a paired drop, "" or DASH


@dataclass(frozen=True)
class TableKind:
    """One of the two tables: which summaries it reads and how it names its unperturbed episodes."""

    benchmark: str                  # the summaries' ``benchmark``
    stage: str                      # the stage that writes them
    title: str
    label: str
    unperturbed: str                # what Δ is measured against
    nominal: bool                   # a column of the unperturbed (nominal) episodes' own rate


ROBUSTNESS = TableKind("robustness", "eval_robustness",
                       "Table R (this project's, not the paper's): Table 1's LIBERO tasks under perturbation, "
                       "success rate (%)", "tab:robustness", "the row's Table 1 episodes", False)
TWIN = TableKind("twin", "eval_twin",
                 "Table R2 (this project's): the real-robot experiment's simulated twin (CubeInBox, §4.4), "
                 "success rate (%)", "tab:twin", "the row's nominal episodes", True)
TITLE, LABEL = ROBUSTNESS.title, ROBUSTNESS.label


def _family_text(spec: Mapping[str, str]) -> str:
    if "pro" in spec:
        return f"LIBERO-PRO `{spec['pro']}` suites"
    return f"scene `{spec['suite']}`" if "suite" in spec else f"visual `{spec['perturb']}`"


def _drop_text(block: Mapping[str, Any] | None) -> str:
    if not block:
        return DASH
    d = block["drop"]
    lo, hi = d["ci95"]
    return f"{d['diff']:+.1f} [{lo:+.1f}, {hi:+.1f}] (n={d['episodes']})"


def _order(m: Mapping[str, Any]) -> list[str]:
    """A summary's families in params order: its JSON is written with sorted keys, so the order is
    kept beside them (``family_order``)."""
    order = list(m.get("family_order") or m["families"])
    if sorted(order) != sorted(m["families"]):
        raise ValueError(f"{m.get('_file')}: family_order {order} does not name its families {sorted(m['families'])}")
    return order


def robustness_rows(metrics: Sequence[Mapping[str, Any]], variants: Sequence[str], kind: TableKind = ROBUSTNESS
                    ) -> tuple[list[str], dict[str, Mapping[str, str]], list[tuple[str, str, list[Cell]]]]:
    """(families in order, their specs, rows as (label, source, cells)): per variant a rate and a
    drop cell per family, then the experts' row. A cell is a :class:`Rate` or text, which each
    renderer formats (:func:`_md`, :func:`_tex`). Families are those of the first summary; a summary
    with other families is an error naming its file (two runs of different params). With
    ``kind.nominal`` each row starts with the nominal episodes' rate (the experts' with theirs)."""
    found = _by_variant(metrics, kind.benchmark)
    present = [v for v in variants if v in found]
    if not present:
        return [], {}, []
    first = found[present[0]]
    families = _order(first)
    specs = {f: first["families"][f]["spec"] for f in families}
    rows: list[tuple[str, str, list[Cell]]] = []
    for v in present:
        m = found[v]
        if _order(m) != families or any(m["families"][f]["spec"] != specs[f] for f in families):
            raise ValueError(f"{m.get('_file')}: perturbation families {list(m['families'])} differ from "
                             f"{first.get('_file')}'s {families}")
        cells: list[Cell] = [rate_from_block(m["nominal"], f"{m.get('_file')}: nominal")] if kind.nominal else []
        for f in families:
            b = m["families"][f]
            cells += [rate_from_block(b["overall"], f"{m.get('_file')}: {f}"), _drop_text(b)]
        rows.append((get_variant(v).label, _source(m), cells))
    expert = [c for f in families
              for c in (rate_from_block(first["families"][f]["expert"], f"expert {f}"), "")]
    if kind.nominal:                # the experts on the nominal scene: the visual families' expert block
        vis = [f for f in families if "perturb" in specs[f]]
        expert = [rate_from_block(first["families"][vis[0]]["expert"]) if vis else DASH] + expert
    rows.append((EXPERT, "measured · the same perturbed episodes", expert))
    return families, specs, rows


def _notes(families: list[str], specs: Mapping[str, Mapping[str, str]], metrics: Sequence[Mapping[str, Any]],
           kind: TableKind = ROBUSTNESS) -> list[str]:
    ns = sorted({int(b["overall"]["episodes"]) for m in metrics if m.get("benchmark") == kind.benchmark
                 for b in m["families"].values()})
    return ["Cells: success rate % (Wilson 95% interval) under the family; Δ: perturbed − unperturbed success on the "
            f"same episodes (same task and init index; the unperturbed ones are {kind.unperturbed}), "
            "percentage points, Newcombe's paired 95% interval (method 10), n = paired episodes.",
            "Families: " + "; ".join(f"{f} = {_family_text(specs[f])}" for f in families)
            + " (docs/robustness.md).",
            f"Episodes per measured cell: {', '.join(map(str, ns))}.",
            "Scripted expert: the same perturbed episodes rolled out by the privileged-state experts; a visual "
            "family changes no simulator state, so there they are the unperturbed episodes.",
            *(["A scene family is another init-state distribution of the same task: its Δ pairs episodes by init "
               "index, not by physical state."] if any("suite" in specs[f] for f in families) else []),
            "Measured by this project at small scale; the paper reports no such table."]


def render_markdown(metrics: Sequence[Mapping[str, Any]], variants: Sequence[str], kind: TableKind = ROBUSTNESS) -> str:
    families, specs, rows = robustness_rows(metrics, variants, kind)
    lines = [f"### {kind.title}", ""]
    if not rows:
        return "\n".join(lines + [f"{DASH} not measured: no {kind.stage} summary."]) + "\n"
    head = ["Model", "Source"] + (["nominal"] if kind.nominal else []) + [h for f in families for h in (f, f"Δ {f} (paired, pp)")]
    ncells = len(head) - 2
    lines += ["| " + " | ".join(head) + " |", "|:--|:--|" + "|".join(["--:"] * ncells) + "|"]
    for label, source, cells in rows:
        name = f"**{_md(label)}**" + ("" if label == EXPERT else " (ours)")
        lines.append("| " + " | ".join([name, _md(source), *(c if isinstance(c, str) else _md_cell(c) for c in cells)]) + " |")
    return "\n".join(lines + [""] + [f"- {n}" for n in _notes(families, specs, metrics, kind)]) + "\n"


def render_latex(metrics: Sequence[Mapping[str, Any]], variants: Sequence[str], kind: TableKind = ROBUSTNESS) -> str:
    families, specs, rows = robustness_rows(metrics, variants, kind)
    nom = ["nominal"] if kind.nominal else []
    ncols = 2 + len(nom) + 2 * len(families)
    out = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex_escape(kind.title)}}}", f"\\label{{{kind.label}}}",
           "\\small", "\\setlength{\\tabcolsep}{3pt}", f"\\begin{{tabular}}{{ll{'c' * (ncols - 2)}}}", "\\toprule",
           " & ".join(f"\\textbf{{{_tex_escape(h)}}}" for h in
                      ["Model", "Source"] + nom + [h for f in families for h in (f, f"Δ {f}")]) + " \\\\", "\\midrule"]
    for label, source, cells in rows:
        tex = [c if c in ("", DASH) else f"{{\\scriptsize {_tex_escape(c)}}}" if isinstance(c, str) else _tex_cell(c)
               for c in cells]
        out.append(" & ".join([f"\\textbf{{{_tex_escape(label)}}}" + ("" if label == EXPERT else " (ours)"),
                               f"{{\\scriptsize {_tex_escape(source)}}}", *tex]) + " \\\\")
    notes = (" ".join(_tex_escape(n.replace("`", "")) for n in _notes(families, specs, metrics, kind)) if rows else
             f"not measured: no {_tex_escape(kind.stage)} summary.")
    out += ["\\bottomrule", "\\end{tabular}", f"\\par\\smallskip\\parbox{{0.95\\linewidth}}{{\\footnotesize {notes}}}",
            "\\end{table}"]
    assert all(line.count("&") == ncols - 1 for line in out if line.endswith("\\\\")), out
    return "\n".join(out) + "\n"


def write_robustness(metrics: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str],
                     variants: Sequence[str]) -> list[Path]:
    """``<out_dir>/tables/robustness.{md,tex}``: Table R, then Table R2 where a twin summary exists;
    returns the paths."""
    kinds = [ROBUSTNESS] + ([TWIN] if any(m.get("benchmark") == TWIN.benchmark for m in metrics) else [])
    paths = []
    for ext, render in (("md", render_markdown), ("tex", render_latex)):
        p = Path(out_dir) / "tables" / f"robustness.{ext}"
        atomic_write(p, "\n".join(render(metrics, variants, k) for k in kinds))
        paths.append(p)
    return paths
