"""The real-robot experiment's twin (CubeInBox, lada.sim.mimicgen.cube_box): its suites and init
states without a simulator, then (slow) the scripted expert on every variation family, the success
check, and the visual families on its scene."""

from __future__ import annotations

import numpy as np
import pytest

from lada.sim.base import MIMICGEN_VARIANTS, TWIN_SUITES, get_suite, make_env, make_expert
from lada.sim.mimicgen import load_init_states
from lada.sim.mimicgen.assets import BOX_INNER_HALF


def test_the_twin_suites_are_registered_apart_from_mimicgens_nine():
    assert TWIN_SUITES == ["CubeInBox", "CubeInBox_pose", "CubeInBox_box"]
    assert not set(TWIN_SUITES) & set(MIMICGEN_VARIANTS)
    nominal = get_suite("CubeInBox")[0]
    assert nominal.instruction == "put the red cube in the box" and nominal.num_inits == 50
    stack = get_suite("Stack_D0")[0]
    assert nominal.protocol == stack.protocol                     # MimicGen's: 84² agentview, horizon 500


def test_each_variation_family_moves_what_it_names_and_nothing_else():
    """Nominal: the box stands still and the cube varies a little. "pose": the cube over a wider
    range, the box where it was. "box": the box moved and turned, the cube as in the nominal scene."""
    nom, pose, box = (load_init_states(s) for s in TWIN_SUITES)
    span = lambda a: np.ptp(a, axis=0)                                       # (4,) x, y, z, yaw ranges
    assert np.all(span(nom["pose__box"]) == 0) and np.all(span(pose["pose__box"]) == 0)
    assert np.array_equal(nom["pose__box"][0], pose["pose__box"][0])
    assert span(box["pose__box"])[0] > 0.15 and span(box["pose__box"])[1] > 0.1 and span(box["pose__box"])[3] > 1.0
    assert span(pose["pose__cubeA"])[0] > 2 * span(nom["pose__cubeA"])[0]
    assert span(pose["pose__cubeA"])[1] > 2 * span(nom["pose__cubeA"])[1]
    for a, b in [(nom["pose__cubeA"], box["pose__cubeA"])]:                  # the same ranges
        assert np.all(a[:, :2].min(0) >= b[:, :2].min(0) - 0.01) and np.all(a[:, :2].max(0) <= b[:, :2].max(0) + 0.01)
    for s in (nom, pose, box):     # the cube never starts inside the box's footprint
        d = np.linalg.norm(s["pose__cubeA"][:, :2] - s["pose__box"][:, :2], axis=1)
        assert d.min() > BOX_INNER_HALF + 0.02


@pytest.mark.slow
@pytest.mark.parametrize("suite", TWIN_SUITES)
def test_the_expert_puts_the_cube_in_the_box_under_each_family(suite):
    """Five init states each; the success check is false at the start and true only once the cube
    lies in the box with the gripper open."""
    from lada.sim.mimicgen.report import run_expert

    task = get_suite(suite)[0]
    env, expert = make_env(task), make_expert(task)
    try:
        env.reset(0)
        assert not env.success()
        wins = [run_expert(env, expert, i, 300)[0] for i in range(5)]
        assert sum(wins) >= 4, (suite, wins)
        if wins[-1]:
            raw = env.raw
            local = raw.body_mat("box").T @ (raw.body_pos("cubeA") - raw.body_pos("box"))
            assert np.all(np.abs(local[:2]) < BOX_INNER_HALF) and not raw.grasping("cubeA")
    finally:
        env.close()


@pytest.mark.slow
def test_visual_families_tint_the_cube_not_the_box_and_leave_the_physics_alone():
    env = make_env(get_suite("CubeInBox")[0], image_size=64)
    try:
        m = env.sim.model._model
        rng = np.random.default_rng(0)
        actions = np.concatenate([rng.uniform(-0.6, 0.6, (12, 6)), -np.ones((12, 1))], 1)

        def rollout(perturb):
            env.set_perturbation(perturb, 7)
            env.reset(3)
            rgba = np.array(m.geom_rgba)
            frame = env.render()["agentview"]
            states = [env.get_state()]
            for a in actions:
                env.step(a)
                states.append(env.get_state())
            return np.stack(states), frame, rgba

        s0, f0, c0 = rollout(())
        s1, f1, c1 = rollout(("light:0.5", "object_color:0.8"))
        assert np.array_equal(s0, s1) and np.abs(f0.astype(int) - f1.astype(int)).mean() > 0.5
        from lada.sim.perturb import scene_geoms
        _, (cube,) = scene_geoms(m, env._movable_bodies())
        _, (box,) = scene_geoms(m, [env.raw.objects["box"].root_body])
        assert not np.array_equal(c0[cube], c1[cube]) and np.array_equal(c0[box], c1[box])
        s2, f2, c2 = rollout(())
        assert np.array_equal(s0, s2) and np.array_equal(f0, f2) and np.array_equal(c0, c2)
    finally:
        env.close()
