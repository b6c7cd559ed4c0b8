"""Expert success table: run each variant's scripted expert on chosen init states."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from lada.sim.base import get_suite, make_env, make_expert


def run_expert(env: Any, expert: Any, init_index: int, max_steps: int) -> tuple[bool, int]:
    """One expert episode from init ``init_index`` -> (success, steps taken)."""
    env.reset(init_index)
    expert.reset(env)
    for step in range(1, max_steps + 1):
        if env.step(expert.act(env)):
            return True, step
    return False, max_steps


def expert_report(variants: list[str], inits: list[int] | range, max_steps: int | None = None,
                  log: Callable[[str], None] | None = None) -> list[dict]:
    """-> one row per variant: ``variant, n, successes, rate, ci_low, ci_high, mean_steps, seconds, failed_inits``.

    ``max_steps`` defaults to the variant's demonstration horizon (400; ThreePieceAssembly 500).
    """
    from lada.sim.demos import horizon
    from lada.stats import wilson_interval

    rows = []
    for v in variants:
        task = get_suite(v)[0]
        env, expert = make_env(task), make_expert(task)
        limit = horizon(task, max_steps)
        t0, res = time.perf_counter(), []
        try:
            for i in inits:
                res.append(run_expert(env, expert, int(i), limit))
                if log:
                    log(f"{v} init {i}: success={res[-1][0]} steps={res[-1][1]}")
        finally:
            env.close()
        ok = np.array([r[0] for r in res], dtype=bool)
        steps = np.array([r[1] for r in res])
        lo, hi = wilson_interval(int(ok.sum()), len(ok))
        rows.append(dict(variant=v, n=len(ok), successes=int(ok.sum()), rate=float(ok.mean()) if len(ok) else 0.0,
                         ci_low=lo, ci_high=hi, mean_steps=float(steps[ok].mean()) if ok.any() else float("nan"),
                         seconds=time.perf_counter() - t0,
                         failed_inits=[int(i) for i, k in zip(inits, ok) if not k]))
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| variant | n | success | 95% CI | mean steps |", "|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['n']} | {r['rate']:.0%} | {r['ci_low']:.2f}–{r['ci_high']:.2f} | {r['mean_steps']:.0f} |"
              for r in rows]
    if rows:
        lines.append(f"| **average** | | {np.mean([r['rate'] for r in rows]):.0%} | | |")
    return "\n".join(lines)
