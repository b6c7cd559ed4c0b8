"""Interval estimates shared by the evaluator's summaries and the report's tables (one Wilson)."""

from __future__ import annotations

from typing import overload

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
