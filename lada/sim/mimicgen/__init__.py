"""The MimicGen task family on robosuite 1.4: Coffee, Stack, StackThree, Threading, ThreePieceAssembly;
and CubeInBox, the real-robot experiment's twin (:data:`lada.sim.base.TWIN_SUITES`).

Importing this package registers the nine variants with :mod:`lada.sim.base` (each suite is one
task with 50 saved init states) without importing robosuite; the env and expert factories import
it on first use.
"""

from __future__ import annotations

import functools
from typing import Any

from lada.sim.base import MIMICGEN_VARIANTS, TWIN_SUITES, TaskSpec, register_suite
from lada.sim.mimicgen.init_states import load_init_states, sample_init_states, write_init_states
from lada.sim.mimicgen.variants import TWIN_VARIANTS, VARIANTS, VariantSpec, get_variant

__all__ = ["VARIANTS", "VariantSpec", "get_variant", "tasks", "make_mimicgen_env", "make_mimicgen_expert",
           "write_init_states", "load_init_states", "sample_init_states", "expert_report"]


def tasks(variant: str) -> list[TaskSpec]:
    """The suite of one variant: a single task whose ``num_inits`` is the shipped init-state count."""
    spec = get_variant(variant)
    n = int(load_init_states(variant)["robot_qpos"].shape[0])
    return [TaskSpec(suite=variant, task_id=0, name=variant, instruction=spec.instruction, num_inits=n,
                     protocol=spec.protocol(), extra={"family": spec.family, "demo_horizon": spec.demo_horizon})]


def make_mimicgen_env(task: TaskSpec, **render_options: Any) -> Any:
    from lada.sim.mimicgen.sim_env import MimicGenSimEnv

    return MimicGenSimEnv(task, **render_options)


def make_mimicgen_expert(task: TaskSpec) -> Any:
    from lada.sim.mimicgen.experts import make_expert

    return make_expert(get_variant(task.suite).family)


def expert_report(variants: list[str], inits: list[int] | range, max_steps: int | None = None,
                  log: Any = None) -> list[dict]:
    """Run each variant's expert on ``inits`` -> one row per variant (success rate, Wilson CI, steps)."""
    from lada.sim.mimicgen.report import expert_report as _report

    return _report(variants, inits, max_steps, log)


if sorted(VARIANTS) != sorted(MIMICGEN_VARIANTS):
    raise RuntimeError(f"variant tables disagree: {sorted(VARIANTS)} vs {sorted(MIMICGEN_VARIANTS)}")
if sorted(TWIN_VARIANTS) != sorted(TWIN_SUITES):
    raise RuntimeError(f"twin tables disagree: {sorted(TWIN_VARIANTS)} vs {sorted(TWIN_SUITES)}")
for _v in MIMICGEN_VARIANTS + TWIN_SUITES:
    register_suite(_v, functools.partial(tasks, _v), make_mimicgen_env, make_mimicgen_expert)
