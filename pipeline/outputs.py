"""The files a stage declares to DVC (its metrics JSON, its per-step curve CSV), written here and
nowhere else, with no MLflow involved: :mod:`pipeline.tracking` mirrors what this module writes,
so a stage's outputs are the same whether a tracking store is reachable or switched off
(``LADA_TRACKING=0``).

Both are written atomically (:mod:`lada.fileio`: a temporary file in the same folder, then
``os.replace``), so a stage killed mid-write leaves the previous file or none, never half a JSON
that DVC would hash.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

from lada.fileio import atomic_write
from pipeline.params import flatten

_LIST_MAX = 4                    # longer numeric lists are data, not metrics


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """``text`` (UTF-8) at ``path`` atomically: :func:`lada.fileio.atomic_write` under its old name."""
    return atomic_write(path, text)


def write_metrics(path: str | os.PathLike[str], metrics: Mapping[str, Any]) -> Path:
    """The DVC metrics file: ``metrics`` as sorted, indented JSON (non-JSON leaves as strings),
    with ``host``: what its numbers ran on (:func:`lada.hostinfo.host_info`: CPU model and SIMD
    flags, BLAS kernel, torch CPU capability, MuJoCo version), unless the caller gave one."""
    from lada.hostinfo import host_info
    body = dict(metrics)
    body.setdefault("host", host_info())
    return atomic_write_text(path, json.dumps(body, indent=2, sort_keys=True, default=str) + "\n")


def numeric_items(metrics: Mapping[str, Any], clean: Any = None) -> dict[str, float]:
    """Flattened numeric leaves of ``metrics`` (bools as 0/1); a short list of numbers (an interval
    ``ci95: [lo, hi]``) becomes ``key.0``, ``key.1``, ...; strings, other lists and None are not
    metrics. ``clean``: a function applied to each key (the tracking store's allowed characters)."""
    key = clean or (lambda k: k)
    out: dict[str, float] = {}
    items: list[tuple[str, Any]] = []
    for k, v in flatten(metrics).items():
        if isinstance(v, (list, tuple)) and 0 < len(v) <= _LIST_MAX and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            items.extend((f"{k}.{i}", x) for i, x in enumerate(v))
        else:
            items.append((k, v))
    for k, v in items:
        if isinstance(v, bool):
            out[key(k)] = float(v)
        elif isinstance(v, (int, float)) or (hasattr(v, "__float__") and not isinstance(v, (str, bytes))):
            try:
                out[key(k)] = float(v)
            except (TypeError, ValueError):
                continue
    return out


def _fmt(v: float | None) -> str:
    if v is None:
        return ""
    v = float(v)
    if not math.isfinite(v):
        return repr(v)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


class Curve:
    """Per-step rows of one stage (``step`` plus the numeric leaves logged at that step), written
    as one CSV with the union of the columns (a row without a column leaves the cell empty)."""

    def __init__(self, path: str | os.PathLike[str] | None) -> None:
        self.path = Path(path) if path else None
        self.rows: list[dict[str, float]] = []

    def add(self, step: int, values: Mapping[str, float]) -> None:
        if self.path is not None:
            self.rows.append({"step": float(step), **values})

    def write(self) -> Path | None:
        """The CSV at ``path`` (nothing when no path was given or no row was added)."""
        if self.path is None or not self.rows:
            return None
        cols = ["step"] + sorted({k for row in self.rows for k in row} - {"step"})
        lines = [",".join(cols)] + [",".join(_fmt(row.get(c)) for c in cols) for row in self.rows]
        return atomic_write_text(self.path, "\n".join(lines) + "\n")
