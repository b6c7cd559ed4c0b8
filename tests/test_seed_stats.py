"""Seed-aware intervals (issue 43): a two-stage bootstrap over training seeds, then episodes."""

from __future__ import annotations

import numpy as np
import pytest

from lada.stats import paired_seed_bootstrap, seed_bootstrap, wilson_interval


def test_one_seed_interval_is_the_episode_interval():
    """With one seed the bootstrap is over episodes alone: close to Wilson's on 84 episodes."""
    x = np.r_[np.ones(16), np.zeros(68)]
    r = seed_bootstrap([x])
    lo, hi = wilson_interval(16, 84)
    assert r.seeds == 1 and r.episodes == 84 and r.estimate == pytest.approx(100 * 16 / 84)
    assert abs(r.lo - 100 * lo) < 3.0 and abs(r.hi - 100 * hi) < 3.0


def test_spread_between_seeds_widens_the_interval():
    """Three seeds at 20 %, 50 % and 80 % (84 episodes each): the pooled 50 % is far less certain
    than 252 episodes of one model would say; three seeds that agree keep it narrow."""
    rng = np.random.default_rng(0)
    apart = [rng.permutation(np.r_[np.ones(k), np.zeros(84 - k)]) for k in (17, 42, 67)]
    agree = [rng.permutation(np.r_[np.ones(42), np.zeros(42)]) for _ in range(3)]
    a, b = seed_bootstrap(apart), seed_bootstrap(agree)
    assert a.estimate == pytest.approx(b.estimate)
    assert a.per_seed == pytest.approx((100 * 17 / 84, 50.0, 100 * 67 / 84))
    assert (a.hi - a.lo) > 2.0 * (b.hi - b.lo)
    lo, hi = wilson_interval(126, 252)
    assert (b.hi - b.lo) == pytest.approx(100 * (hi - lo), abs=3.0)


def test_paired_difference_pools_within_seed_pairs():
    """first beats second by 10 pp in every seed, on the same episodes: +10 with an interval
    that excludes 0; the sign of a seed's difference is its own (per_seed)."""
    keys = [f"libero_goal/1/{i}" for i in range(60)]
    first, second = [], []
    for s in range(3):
        a = {k: int(i < 30) for i, k in enumerate(keys)}
        b = {k: int(i < 24) for i, k in enumerate(keys)}
        first.append(a)
        second.append(b)
    r = paired_seed_bootstrap(first, second)
    assert r.estimate == pytest.approx(10.0) and r.per_seed == pytest.approx((10.0, 10.0, 10.0))
    assert r.lo > 0 and r.hi < 25
    flipped = paired_seed_bootstrap(first[:1] + [second[1]], second[:1] + [first[1]])
    assert flipped.per_seed == pytest.approx((10.0, -10.0)) and flipped.lo < 0 < flipped.hi


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="0/1"):
        seed_bootstrap([np.array([0, 2])])
    with pytest.raises(ValueError, match="at least one seed"):
        seed_bootstrap([])
    with pytest.raises(ValueError, match="same seeds"):
        paired_seed_bootstrap([{"a": 1}], [])
    with pytest.raises(ValueError, match="no episode in common"):
        paired_seed_bootstrap([{"a": 1}], [{"b": 1}])


def test_bootstrap_is_reproducible():
    x = [np.r_[np.ones(5), np.zeros(15)], np.r_[np.ones(9), np.zeros(11)]]
    assert seed_bootstrap(x) == seed_bootstrap(x)
