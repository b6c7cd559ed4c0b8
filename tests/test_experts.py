"""Scripted LIBERO expert skills: skill planning from BDDL goals and (slow) each
articulation skill solving a real task from a fixed official init state."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim.base import get_suite, make_env, make_expert  # noqa: E402
from lada.sim.experts import PickPlace, plan_skills  # noqa: E402
from lada.sim.experts_articulated import Drawer, Knob  # noqa: E402


def test_plan_orders_open_then_knobs_then_place_then_close():
    task = get_suite("libero_10")[9]
    goal = [["close", "microwave_1"], ["in", "mug_1", "microwave_1_heating_region"],
            ["turnon", "flat_stove_1"], ["open", "wooden_cabinet_1_top_region"]]
    skills = plan_skills(goal, task)             # no env: predicates only
    assert [type(s) for s in skills] == [Drawer, Knob, PickPlace, Drawer]
    assert skills[0].want_open and not skills[3].want_open and skills[1].want_on


def test_plan_names_an_uncovered_predicate():
    task = get_suite("libero_goal")[0]
    with pytest.raises(NotImplementedError, match="stack"):
        plan_skills([["stack", "a", "b"]], task)


def _solve(suite: str, task_id: int, init: int) -> tuple[bool, list[str]]:
    task = get_suite(suite)[task_id]
    env = make_env(task)
    try:
        env.reset(init)
        for _ in range(task.protocol.num_wait_steps):
            env.step(np.array(task.protocol.wait_action, dtype=float))
        expert = make_expert(task)
        expert.reset(env)
        kinds = [type(s).__name__ for s in expert.skills]
        for _ in range(task.protocol.max_steps):
            if env.step(expert.act(env)):
                return env.success(), kinds
        return False, kinds
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("suite, task_id, skills", [
    ("libero_goal", 0, ["Drawer"]),                  # open the middle drawer
    ("libero_90", 0, ["Drawer"]),                    # close the top drawer
    ("libero_goal", 7, ["Knob"]),                    # turn on the stove
    ("libero_goal", 3, ["Drawer", "PickPlace"]),     # a closed drawer is opened before the bowl goes in
    ("libero_90", 33, ["DoorClose"]),                # close the microwave
], ids=["drawer_open", "drawer_close", "knob_on", "drawer_then_pick_place", "door_close"])
def test_articulated_expert_composes_its_skills_and_solves(suite, task_id, skills):
    ok, kinds = _solve(suite, task_id, 0)
    assert kinds == skills and ok
