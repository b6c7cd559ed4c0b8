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
def test_drawer_open_solves_open_the_middle_drawer():
    ok, kinds = _solve("libero_goal", 0, 0)
    assert kinds == ["Drawer"] and ok


@pytest.mark.slow
def test_drawer_close_solves_close_the_top_drawer():
    ok, kinds = _solve("libero_90", 0, 0)
    assert kinds == ["Drawer"] and ok


@pytest.mark.slow
def test_knob_solves_turn_on_the_stove():
    ok, kinds = _solve("libero_goal", 7, 0)
    assert kinds == ["Knob"] and ok


@pytest.mark.slow
def test_closed_drawer_is_opened_before_putting_the_bowl_in():
    ok, kinds = _solve("libero_goal", 3, 0)
    assert kinds == ["Drawer", "PickPlace"] and ok


@pytest.mark.slow
def test_door_close_solves_close_the_microwave():
    ok, kinds = _solve("libero_90", 33, 0)
    assert kinds == ["DoorClose"] and ok
