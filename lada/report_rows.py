"""The data of a measured table row (a success rate k/n with its interval, a row of them), the
Markdown escaping and the figure helpers: shared by :mod:`lada.report` and the modules beside it
(:mod:`lada.report_seeds`, :mod:`lada.report_generalization`, :mod:`lada.report_robustness`),
which it imports none of.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from lada.fileio import atomic_write
from lada.stats import PairedDiff, wilson_interval

DASH = "—"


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
    seed_episodes: Mapping[Any, Mapping[str, int]] | None = None   # train_seed -> episodes (lada.report_seeds)
    per_seed: tuple[tuple[Any, "Rate | None"], ...] = ()          # (seed, its Avg) with >= 2 seeds
    paired_per_seed: tuple[tuple[Any, float], ...] = ()           # (seed, LaDA - row within it, pp)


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


def _md(s: str) -> str:
    """Escape what GitHub Markdown would read as emphasis or a column break ("CLIP-RT*")."""
    return s.replace("\\", "\\\\").replace("*", "\\*").replace("_", "\\_").replace("|", "\\|")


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
