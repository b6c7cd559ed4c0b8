"""Scripted LIBERO expert skills: skill planning from BDDL goals and (slow) each
articulation skill solving a real task from a fixed official init state."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim.base import get_suite, make_env, make_expert  # noqa: E402
from lada.sim.experts.articulated import Drawer, Knob  # noqa: E402
from lada.sim.experts.dispatch import plan_skills  # noqa: E402
from lada.sim.experts.geom import find_handle, hand_clearance, push_path, segment_distance  # noqa: E402
from lada.sim.experts.pick_place import PickPlace  # noqa: E402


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


def test_push_path_is_straight_when_clear_and_detours_round_a_box():
    start, goal = np.array([0.0, 0.0]), np.array([0.0, 0.3])
    assert len(push_path(start, goal, 0.05, np.zeros((0, 4)))) == 1        # one leg, to the goal
    box = np.array([[-0.03, 0.12, 0.03, 0.18]])                            # square on the line
    path = push_path(start, goal, 0.05, box)
    assert len(path) == 2 and np.linalg.norm(path[-1] - goal) <= 0.025 * np.sqrt(2) + 1e-9
    # The detour's legs keep the disc out of the box: every sample is >= radius from it.
    legs = np.concatenate([np.linspace(a, b, 50) for a, b in zip([start, path[0]], path)])
    gap = np.maximum(np.maximum(box[0, :2] - legs, legs - box[0, 2:]), 0.0)
    assert np.linalg.norm(gap, axis=1).min() >= 0.05 - 1e-3
    # Out of reach on one side: the detour goes round the other.
    side = np.sign(path[0][0])
    far = push_path(start, goal, 0.05, box, reach=(np.array([-side * 0.5, 0.15]), 0.55))
    assert np.sign(far[0][0]) == -side


def test_hand_clearance_prefers_the_yaw_that_misses_a_neighbour():
    # A box 9 cm along +x of the hand: closing along x (yaw 0) overlaps it, along y clears it.
    box = np.array([[0.08, -0.02, 0.12, 0.02]])
    clear = hand_clearance(np.zeros((1, 2)), np.array([0.0, np.pi / 2]), box)
    assert clear[0] < 0 < clear[1]


def _box(lo, hi) -> np.ndarray:
    """Corners (8, 3) of the axis-aligned box [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _ring(radius: float, z0: float, z1: float, n: int = 12) -> list[np.ndarray]:
    """A cylinder wall of n thin boxes of height z0..z1 round the z axis."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = radius * np.array([np.cos(a), np.sin(a)])
        out.append(_box([*(c - 0.005), z0], [*(c + 0.005), z1]))
    return out


def test_find_handle_tells_a_lidded_pot_from_an_open_mug():
    handle = [_box([0.05, -0.008, 0.06], [0.07, 0.008, 0.10]), _box([0.07, -0.008, 0.04], [0.09, 0.008, 0.10])]
    spout = [_box([-0.055, -0.006, 0.07], [-0.045, 0.006, 0.09])]
    base = [_box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.01])]
    lid = [_box([-0.01, -0.01, 0.0], [0.01, 0.01, 0.11])]           # a column up the axis to the top
    pot = np.stack(base + lid + _ring(0.04, 0.0, 0.11) + spout + handle)
    mask, open_top = find_handle(pot)
    assert not open_top and mask.sum() == 2 and mask[-2:].all()    # the handle, not the spout
    mug = np.stack(base + _ring(0.04, 0.0, 0.11) + handle)
    mask, open_top = find_handle(mug)
    assert open_top and mask[-2:].all() and mask.sum() == 2


def test_segment_distance_measures_to_the_nearest_point_of_the_segment():
    pts = np.array([[0.5, 0.2], [-0.3, 0.0], [1.0, -0.1]])
    np.testing.assert_allclose(segment_distance(pts, np.zeros(2), np.array([1.0, 0.0])), [0.2, 0.3, 0.1])


def test_plan_spreads_objects_put_on_one_region_and_not_those_put_in_one():
    task = get_suite("libero_10")[8]
    goal = [["on", "moka_pot_1", "flat_stove_1_cook_region"], ["on", "moka_pot_2", "flat_stove_1_cook_region"],
            ["in", "a_1", "basket_1_contain_region"], ["in", "b_1", "basket_1_contain_region"]]
    skills = plan_skills(goal, task)
    assert [s.slot for s in skills] == [(0, 2), (1, 2), (0, 1), (0, 1)]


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
    ("libero_goal", 5, ["Push"]),                    # slide the plate round the cream cheese
    ("libero_10", 3, ["PickPlace", "Drawer"]),       # bowl into the open bottom drawer, then shut it
    ("libero_10", 8, ["Knob", "PickPlace", "PickPlace"]),   # two moka pots by their handles, side by side
    ("libero_10", 9, ["InsertPlace", "DoorClose"]),  # the mug in through the microwave's opening
], ids=["drawer_open", "drawer_close", "knob_on", "drawer_then_pick_place", "door_close", "push",
        "bottom_drawer_place_close", "two_pots_by_handle", "mug_into_microwave"])
def test_articulated_expert_composes_its_skills_and_solves(suite, task_id, skills):
    ok, kinds = _solve(suite, task_id, 0)
    assert kinds == skills and ok
