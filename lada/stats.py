"""Interval estimates shared by the evaluator's summaries and the report's tables: one Wilson
interval, and the paired difference of two variants rolled out on the same episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, overload

import numpy as np


@overload
def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]: ...
@overload
def wilson_interval(k: np.ndarray, n: np.ndarray, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]: ...


def wilson_interval(k, n, z=1.96):
    """Wilson score interval for k successes of n trials, (0, 1) where n == 0.

    Scalars give a pair of floats; arrays of one shape give a pair of arrays (vectorised, for the
    tables). Counts outside 0 <= k <= n raise, naming them."""
    ka, na = np.asarray(k, float), np.asarray(n, float)
    if ka.shape != na.shape:
        raise ValueError(f"wilson_interval: k and n differ in shape, {ka.shape} vs {na.shape}")
    bad = (na < 0) | (ka < 0) | (ka > na)
    if bad.any():
        raise ValueError(f"wilson_interval needs 0 <= k <= n, got k={k}, n={n}")
    safe = np.maximum(na, 1)
    p = ka / safe
    den = 1 + z * z / safe
    centre = (p + z * z / (2 * safe)) / den
    half = z * np.sqrt(p * (1 - p) / safe + z * z / (4 * safe * safe)) / den
    # clip: rounding leaves -1e-17 at k=0 and 1+1e-16 at k=n
    lo = np.where(na > 0, np.clip(centre - half, 0.0, 1.0), 0.0)
    hi = np.where(na > 0, np.clip(centre + half, 0.0, 1.0), 1.0)
    if ka.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


@dataclass(frozen=True)
class PairedDiff:
    """``a - b`` in percentage points over ``n`` paired episodes, with its 95% interval."""

    diff: float
    lo: float
    hi: float
    n: int
    unpaired: int = 0                 # episodes of either side with no partner (left out)


def newcombe_paired_interval(a: int, b: int, c: int, d: int, z: float = 1.96) -> tuple[float, float, float]:
    """Difference p1 - p2 of two paired proportions and its 95% interval (Newcombe 1998, method 10:
    the hybrid score interval without continuity correction, built from the two Wilson intervals
    and the phi correlation of the pairs). ``a``: both succeed, ``b``: only the first, ``c``: only
    the second, ``d``: neither. Proportions in [0, 1]; n = 0 gives (0, -1, 1)."""
    n = a + b + c + d
    if n == 0:
        return 0.0, -1.0, 1.0
    p1, p2 = (a + b) / n, (a + c) / n
    (l1, l2), (u1, u2) = wilson_interval(np.array([a + b, a + c]), np.array([n, n]), z)
    denom = float(a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(denom) if denom > 0 else 0.0
    delta = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    eps = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    theta = p1 - p2
    return theta, max(theta - delta, -1.0), min(theta + eps, 1.0)


def paired_difference(first: Mapping[str, int], second: Mapping[str, int]) -> PairedDiff:
    """``first - second`` success over the episodes both were rolled out on (``episode key -> 0|1``,
    the eval summaries' ``episodes``), in percentage points with Newcombe's paired interval."""
    common = sorted(set(first) & set(second))
    x = np.array([int(first[k]) for k in common], dtype=int)
    y = np.array([int(second[k]) for k in common], dtype=int)
    a, b = int(np.sum(x & y)), int(np.sum(x & (1 - y)))
    c, d = int(np.sum((1 - x) & y)), int(np.sum((1 - x) & (1 - y)))
    theta, lo, hi = newcombe_paired_interval(a, b, c, d)
    unpaired = len(set(first) ^ set(second))
    return PairedDiff(100.0 * theta, 100.0 * lo, 100.0 * hi, len(common), unpaired)
