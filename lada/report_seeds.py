"""Table rows over training seeds: Tables 1 and 3 pool each variant's seed replicas.

A variant's row may rest on several evaluation summaries, one per training seed (``train_seed``:
``eval_libero@lada``, ``eval_libero@lada-s1``, ... on the same episodes). A cell pools the seeds'
episodes, k of n. With one seed its interval is Wilson's over episodes (that model's rollouts
only); with two or more it is the two-stage cluster bootstrap of :func:`lada.stats.seed_bootstrap`
(seeds drawn with replacement, then each drawn seed's episodes), so a row's interval counts the
spread between trained models as well as between rollouts. The paired difference to LaDA is taken
within each seed, on the episodes both seeds' models were rolled out on, and pooled the same way
(:func:`lada.stats.paired_seed_bootstrap`); with one seed it is Newcombe's paired interval.

Pure functions; :mod:`lada.report` renders the rows, :func:`plot_seeds` draws the strip plot.
The row types are :mod:`lada.report_rows`'s: this module imports nothing of :mod:`lada.report`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lada import variants as V
from lada.report_rows import MeasuredRow, Rate, _figure, _fmt_params, _md, _save, _source, pooled, rate_from_block
from lada.stats import PairedDiff, paired_difference, paired_seed_bootstrap, seed_bootstrap

SEED_NOTE = ("Rows over {seeds} training seeds pool the seeds' episodes, and their intervals replace Wilson's "
             "and Newcombe's: a cell's is a two-stage cluster bootstrap (seeds with replacement, then each "
             "seed's episodes; 20000 replicates, percentile 95 %), the paired column is taken within each "
             "seed on the same episodes and pooled the same way; each is widened where needed to contain "
             "the episodes-only interval (Wilson's, Newcombe's), which a bootstrap of all-equal outcomes "
             "collapses to a point. Per seed lists each seed's Avg. A row of one seed keeps Wilson's "
             "interval, which counts that one model's episodes only.")


def by_variant_seed(metrics: Iterable[Mapping[str, Any]], benchmark: str) -> dict[str, dict[int | None, Mapping[str, Any]]]:
    """``{variant: {train_seed: summary}}`` of one benchmark's summaries; two summaries of one
    variant and seed are an error naming both files (two runs of one model would count twice)."""
    found: dict[str, dict[int | None, Mapping[str, Any]]] = {}
    for m in metrics:
        if m.get("benchmark") != benchmark:
            continue
        v, s = str(m.get("variant", "?")), m.get("train_seed")
        seeds = found.setdefault(v, {})
        if s in seeds:
            raise ValueError(f"two {benchmark} summaries for variant {v}, seed {s}: "
                             f"{seeds[s].get('_file')} and {m.get('_file')}")
        seeds[s] = m
    return found


def _order(seeds: Iterable[int | None]) -> list[int | None]:
    return sorted(seeds, key=lambda s: (s is None, s if s is not None else 0))


def episodes_of(m: Mapping[str, Any] | None, suites: Sequence[str]) -> dict[str, int]:
    """A summary's ``episodes`` (key ``<suite>/...`` -> 0|1) within ``suites``."""
    return {k: int(x) for k, x in ((m or {}).get("episodes") or {}).items() if k.split("/")[0] in suites}


def seed_rate(per_seed: Sequence[Mapping[str, int]]) -> Any:
    """A :class:`lada.report.Rate` pooled over seeds (each seed's episode outcomes): Wilson's
    interval for one seed, the cluster bootstrap's for several; None without episodes."""
    outcomes = [np.fromiter(e.values(), dtype=np.int64) for e in per_seed if e]
    if not outcomes:
        return None
    k, n = int(sum(o.sum() for o in outcomes)), int(sum(len(o) for o in outcomes))
    wilson = Rate.of(k, n)
    if len(outcomes) == 1:
        return wilson
    b = seed_bootstrap(outcomes)
    # never narrower than the episodes-only interval: where every episode has one outcome (0/63) the
    # bootstrap's replicates all agree and its interval collapses to a point
    return Rate(k, n, b.estimate, min(b.lo, wilson.lo), max(b.hi, wilson.hi))


def seeded_rows(metrics: Iterable[Mapping[str, Any]], benchmark: str, suites: Sequence[str],
                variants: Sequence[str]) -> list[Any]:
    """One :class:`lada.report.MeasuredRow` per variant (``variants`` first, then any other found),
    pooled over its seeds; then each row's paired difference to LaDA (:func:`with_seed_pairs`)."""
    found = by_variant_seed(metrics, benchmark)
    rows = []
    for v in [*variants, *sorted(set(found) - set(variants))]:
        seeds = found.get(v) or {}
        order = _order(seeds)
        first = seeds[order[0]] if order else None
        eps = {s: e for s in order if (e := episodes_of(seeds[s], suites))}     # seeds with episodes
        if len(order) <= 1:           # one model: the evaluator's own blocks (Wilson per column)
            per = (first or {}).get("per_suite", (first or {}).get("suite", {}))
            vals = tuple(rate_from_block(per.get(s), f"{(first or {}).get('_file', benchmark)}:{s}") for s in suites)
            avg, per_seed = pooled(vals), ()
        else:
            vals = tuple(seed_rate([episodes_of(seeds[s], [col]) for s in order]) for col in suites)
            avg = seed_rate([eps.get(s, {}) for s in order]) if all(vals) else None
            per_seed = tuple((s, seed_rate([eps.get(s, {})])) for s in order)
        inputs = (first or {}).get("policy_inputs")
        rows.append(MeasuredRow(v, V.label(v), _source(first), vals, avg, _fmt_params((first or {}).get("n_params")),
                                eps.get(order[0]) if order else None, inputs=tuple(inputs) if inputs else None,
                                seed_episodes=eps or None, per_seed=per_seed))
    return with_seed_pairs(rows)


def with_seed_pairs(rows: Sequence[Any], reference: str = V.REFERENCE_VARIANT) -> list[Any]:
    """Each row but the reference's gains ``paired``: reference - row, within the seeds both have,
    on their common episodes: Newcombe's interval for one common seed, the paired cluster
    bootstrap for several."""
    ref = next((r for r in rows if r.variant == reference and r.seed_episodes), None)
    out = []
    for r in rows:
        if ref is not None and r.variant != reference and r.seed_episodes:
            common = [s for s in ref.seed_episodes if s in r.seed_episodes]
            if len(common) == 1:
                r = dataclasses.replace(r, paired=paired_difference(ref.seed_episodes[common[0]], r.seed_episodes[common[0]]))
            elif common:
                b = paired_seed_bootstrap([ref.seed_episodes[s] for s in common], [r.seed_episodes[s] for s in common])
                unpaired = sum(len(set(ref.seed_episodes[s]) ^ set(r.seed_episodes[s])) for s in common)
                # as seed_rate: at least Newcombe's interval over the pooled pairs (keys made unique per seed)
                nc = paired_difference({f"{s}|{e}": x for s in common for e, x in ref.seed_episodes[s].items()},
                                       {f"{s}|{e}": x for s in common for e, x in r.seed_episodes[s].items()})
                r = dataclasses.replace(r, paired=PairedDiff(b.estimate, min(b.lo, nc.lo), max(b.hi, nc.hi),
                                                             b.episodes, unpaired),
                                        paired_per_seed=tuple(zip(common, b.per_seed)))
        out.append(r)
    return out


def seeds_text(row: Any) -> str:
    """The Per seed cell: ``s0 47.6 · s1 52.4 · s2 40.5`` (each seed's Avg, %); "—" for one seed."""
    if not row.per_seed:
        return "—"
    return " · ".join(f"s{s} {r.pct:.1f}" if r is not None else f"s{s} —" for s, r in row.per_seed)


def seed_counts(rows: Sequence[Any]) -> list[int]:
    return sorted({len(r.seed_episodes) for r in rows if r.seed_episodes})


def plot_seeds(rows: Sequence[Any], path: str | os.PathLike[str], title: str) -> Path:
    """The strip plot of a seeded table: per variant, each seed's Avg (dots), the pooled rate and its
    seed-aware interval (bar); right, each seed's paired difference to LaDA and the pooled one."""
    fig, axes = _figure(2, width=4.6)
    shown = [r for r in rows if r.avg is not None]
    for i, r in enumerate(shown):
        ax = axes[0]
        ys = [s.pct for _, s in r.per_seed if s is not None] or [r.avg.pct]
        ax.scatter(np.full(len(ys), i) + np.linspace(-0.12, 0.12, len(ys)), ys, s=18, color="C0", zorder=3)
        ax.errorbar([i + 0.3], [r.avg.pct], yerr=[[r.avg.pct - r.avg.lo], [r.avg.hi - r.avg.pct]],
                    fmt="s", color="k", capsize=3)
    axes[0].set_xticks(range(len(shown)), [r.model for r in shown], rotation=20)
    axes[0].set_ylabel("success over the row's columns (%)")
    axes[0].set_ylim(-2, 102)
    axes[0].set_title("per seed (dots), pooled (square, 95 %)", fontsize=9)
    ax = axes[1]
    paired = [r for r in shown if r.paired is not None]
    for i, r in enumerate(paired):
        ys = [d for _, d in r.paired_per_seed]
        if ys:
            ax.scatter(np.full(len(ys), i) + np.linspace(-0.12, 0.12, len(ys)), ys, s=18, color="C1", zorder=3)
        ax.errorbar([i + 0.3], [r.paired.diff], yerr=[[r.paired.diff - r.paired.lo], [r.paired.hi - r.paired.diff]],
                    fmt="s", color="k", capsize=3)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(range(len(paired)), [r.model for r in paired], rotation=20)
    ax.set_ylabel("LaDA − row, paired (pp)")
    ax.set_title("within each seed, pooled (95 %)", fontsize=9)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------- pretraining over seeds

# (column, getter of the held-out block, what it is read against): each a ratio, so the seeds'
# spread reads the same whatever the split's size
PRETRAIN_COLUMNS: tuple[tuple[str, Any], ...] = (
    ("translation bal. acc. / chance", lambda h: h["balanced_accuracy"]["translation"] / h["balanced_chance"]["translation"]),
    ("rotation bal. acc. / chance", lambda h: h["balanced_accuracy"]["rotation"] / h["balanced_chance"]["rotation"]),
    ("gripper bal. acc. / chance", lambda h: h["balanced_accuracy"]["gripper"] / h["balanced_chance"]["gripper"]),
    ("L_a excess ratio", lambda h: h["contrastive"]["L_a"]["excess_ratio"]),
    ("L_m excess ratio", lambda h: h["contrastive"]["L_m"]["excess_ratio"]),
    ("retrieval / majority", lambda h: h["retrieval_accuracy"] / h["retrieval_majority"]),
)


def _value(get: Any, heldout: Mapping[str, Any]) -> float | None:
    try:
        return float(get(heldout))
    except (KeyError, TypeError, ZeroDivisionError):
        return None


def pretraining_markdown(runs: Mapping[str, Mapping[str, Any]], variants: Sequence[str]) -> str:
    """The pretraining diagnostics over seeds, held out: per variant the mean ± sample standard
    deviation over its runs (``runs``: run name (``lada``, ``lada-s1``) -> its pretrain metrics),
    then each seed's value. A run without a held-out block (its split was empty) is listed as such."""
    by_variant: dict[str, list[tuple[int | None, Mapping[str, Any]]]] = {}
    for name, m in runs.items():
        v, s = V.parse_run(name)
        by_variant.setdefault(v, []).append((m.get("seed", s), m))
    lines = ["### Pretraining over seeds (held out; ours, small-scale)", "",
             "| Variant | seeds | " + " | ".join(c for c, _ in PRETRAIN_COLUMNS) + " |",
             "|:--|--:|" + "--:|" * len(PRETRAIN_COLUMNS)]
    seeds_lines = []
    for v in [*variants, *sorted(set(by_variant) - set(variants))]:
        got = sorted(by_variant.get(v, []), key=lambda x: (x[0] is None, x[0] or 0))
        held = [(s, m["heldout"]) for s, m in got if m.get("heldout")]
        if not held:
            continue
        cells = []
        for col, get in PRETRAIN_COLUMNS:
            vals = [(s, _value(get, h)) for s, h in held]
            x = np.array([y for _, y in vals if y is not None])
            if len(x) == 0:           # a diagnostic the variant's objective has not (CLIP-RT*: no L_a, L_m)
                cells.append("—")
                continue
            cells.append(f"{x.mean():.3f} ± {x.std(ddof=1):.3f}" if len(x) > 1 else f"{x[0]:.3f}")
            seeds_lines.append((v, col, ", ".join(f"s{'?' if s is None else s} {y:.3f}" for s, y in vals if y is not None)))
        lines.append(f"| {_md(V.label(v))} | {len(held)} | " + " | ".join(cells) + " |")
    lines += ["", "- Mean ± sample standard deviation over the variant's training seeds (one seed: its value). "
              "Balanced accuracy is each primitive head's, over the held-out frames, against chance "
              "(1 / classes); the excess ratio is the contrastive loss above its entropy floor over the "
              "uniform prediction's (lower is better; docs/contrastive.md); retrieval is top-1 action "
              "retrieval against always answering the majority primitive. Per seed:"]
    lines += [f"  - {_md(V.label(v))}, {col}: {vals}" for v, col, vals in seeds_lines]
    return "\n".join(lines) + "\n"
