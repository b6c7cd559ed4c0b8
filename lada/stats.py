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


@dataclass(frozen=True)
class SeedInterval:
    """A success rate (or a paired difference) pooled over training seeds and their episodes, in
    percentage points, with a two-stage bootstrap interval (``level``, percentile method).

    ``per_seed``: each seed's own rate (or difference). With one seed the interval counts episodes
    only, and ``seeds == 1`` says so: it is no statement about the method's spread over seeds."""

    estimate: float
    lo: float
    hi: float
    seeds: int
    episodes: int
    per_seed: tuple[float, ...]


def _percentile_interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(samples, [a, 1.0 - a])
    return float(lo), float(hi)


def seed_bootstrap(outcomes: list[np.ndarray] | tuple[np.ndarray, ...], n_boot: int = 20000,
                   level: float = 0.95, rng_seed: int = 0) -> SeedInterval:
    """Pooled success over seeds and episodes: ``outcomes[s]`` holds seed s's 0/1 episode outcomes.

    A cluster bootstrap, two stages, as the variance has two sources: draw S seeds with
    replacement (the training run's spread), then each drawn seed's episodes with replacement
    (the rollouts' spread). For 0/1 outcomes the second stage is a Binomial(n_s, p_s) draw,
    so each replicate costs O(S) and the whole is vectorised: (n_boot, S) draws at once. The
    estimate is all successes over all episodes; the interval is the replicates' percentiles."""
    if not outcomes or any(len(o) == 0 for o in outcomes):
        raise ValueError("seed_bootstrap needs at least one seed, each with at least one episode")
    x = [np.asarray(o, dtype=np.int64) for o in outcomes]
    if any(((o != 0) & (o != 1)).any() for o in x):
        raise ValueError("seed_bootstrap: outcomes must be 0/1")
    n = np.array([len(o) for o in x], dtype=np.int64)                 # (S,)
    k = np.array([int(o.sum()) for o in x], dtype=np.int64)           # (S,)
    rng = np.random.default_rng(rng_seed)
    idx = rng.integers(0, len(x), size=(n_boot, len(x)))              # (B, S) seeds drawn
    draws = rng.binomial(n[idx], k[idx] / n[idx])                     # (B, S) successes
    rates = 100.0 * draws.sum(axis=1) / n[idx].sum(axis=1)            # (B,)
    lo, hi = _percentile_interval(rates, level)
    est = 100.0 * k.sum() / n.sum()
    return SeedInterval(float(est), min(lo, est), max(hi, est), len(x), int(n.sum()),
                        tuple(float(v) for v in 100.0 * k / n))


def paired_seed_bootstrap(first: list[Mapping[str, int]], second: list[Mapping[str, int]],
                          n_boot: int = 20000, level: float = 0.95, rng_seed: int = 0) -> SeedInterval:
    """``first - second`` success over seeds, paired within each seed on the episodes both were
    rolled out on (``first[s]``, ``second[s]``: episode key -> 0|1, the eval summaries'
    ``episodes`` for training seed s of each variant). The same two-stage bootstrap as
    :func:`seed_bootstrap` on the per-episode differences in {-1, 0, +1}: drawing a seed's paired
    episodes with replacement is a Multinomial over its counts of the three values."""
    if len(first) != len(second) or not first:
        raise ValueError(f"paired_seed_bootstrap needs the same seeds on both sides, got {len(first)} and {len(second)}")
    counts, per = [], []
    for s, (a, b) in enumerate(zip(first, second)):
        common = sorted(set(a) & set(b))
        if not common:
            raise ValueError(f"paired_seed_bootstrap: seed index {s} has no episode in common")
        d = np.array([int(a[e]) - int(b[e]) for e in common], dtype=np.int64)
        counts.append([(d == 1).sum(), (d == 0).sum(), (d == -1).sum()])
        per.append(100.0 * d.mean())
    c = np.array(counts, dtype=np.int64)                              # (S, 3): +1, 0, -1
    n = c.sum(axis=1)                                                 # (S,)
    rng = np.random.default_rng(rng_seed)
    idx = rng.integers(0, len(c), size=(n_boot, len(c)))              # (B, S)
    draws = rng.multinomial(n[idx], c[idx] / n[idx][..., None])       # (B, S, 3)
    diffs = 100.0 * (draws[..., 0] - draws[..., 2]).sum(axis=1) / n[idx].sum(axis=1)
    lo, hi = _percentile_interval(diffs, level)
    est = 100.0 * float((c[:, 0] - c[:, 2]).sum()) / float(n.sum())
    return SeedInterval(est, min(lo, est), max(hi, est), len(c), int(n.sum()), tuple(per))
