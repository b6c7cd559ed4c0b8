"""RobosuiteSceneMixin._step_raw, the control step every LIBERO and MimicGen env takes: it leaves out
robosuite's redundant forwards (mj_step1/mj_step2 around the controller) and its unused observables,
and runs the substeps' controller through lada.sim.substep, so it must simulate exactly what
robosuite's own ``env.step`` does, controls included, through resets (each builds a new
controller), init states and scripted experts' contacts, and keep robosuite's order for an RK4 model."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim.base import get_suite, make_env, make_expert  # noqa: E402
from lada.sim.substep import SubstepControl, substep_control  # noqa: E402


def _episode(env, expert, init: int, steps: int, robosuite_step: bool,
             integrator: int | None = None) -> tuple[np.ndarray, list[bool]]:
    """Reset to ``init`` (then set ``integrator``, if given) and run the expert ``steps`` steps
    -> (states (T, S), done flags)."""
    env.reset(init)
    if integrator is not None:
        env.sim.model._model.opt.integrator = integrator
    expert.reset(env)
    states, dones = [], []
    for _ in range(steps):
        a = expert.act(env)
        if robosuite_step:                       # robosuite 1.4's own MujocoEnv.step
            env.raw.step(a)
            done = env.success()
        else:
            done = env.step(a)
        # the controls too: the substep control (lada.sim.substep) writes them
        states.append(np.concatenate([env.get_state(), env.sim.data.ctrl]))
        dones.append(done)
    return np.stack(states), dones


@pytest.mark.parametrize("suite, steps", [("libero_object", 120), ("Stack_D0", 120), ("Coffee_D0", 60)])
def test_our_step_simulates_exactly_what_robosuites_step_does(suite, steps):
    task = get_suite(suite)[0]
    env, expert = make_env(task), make_expert(task)
    try:
        for init in (0, 1):          # the second episode follows a reset of a used env
            ours, done_ours = _episode(env, expert, init, steps, robosuite_step=False)
            theirs, done_theirs = _episode(env, expert, init, steps, robosuite_step=True)
            np.testing.assert_array_equal(ours, theirs)
            assert done_ours == done_theirs
            assert np.abs(ours[-1] - ours[0]).max() > 1e-3          # the expert did move the scene
        assert "forward" not in vars(env.sim)       # the controller's no-op forward is gone after a step
        assert isinstance(env._substep_control(), SubstepControl)   # our envs take the fast substeps
    finally:
        env.close()


def test_an_rk4_model_keeps_robosuites_order():
    """mj_step2 integrates RK4 with Euler, so an RK4 model must take the old loop, not the split."""
    import mujoco

    task = get_suite("Stack_D0")[0]
    env, expert = make_env(task), make_expert(task)
    rk4 = int(mujoco.mjtIntegrator.mjINT_RK4)
    try:
        ours, _ = _episode(env, expert, 0, 30, robosuite_step=False, integrator=rk4)
        theirs, _ = _episode(env, expert, 0, 30, robosuite_step=True, integrator=rk4)
        np.testing.assert_array_equal(ours, theirs)
    finally:
        env.close()


def test_the_substep_control_falls_back_to_robosuite_where_it_does_not_apply():
    """A controller with an interpolator (or any other configuration it does not reproduce) keeps
    robosuite's ``_pre_action``; a new controller after a reset gets a new SubstepControl."""
    task = get_suite("Stack_D0")[0]
    env = make_env(task)
    try:
        env.reset(0)
        first = env._substep_control()
        assert isinstance(first, SubstepControl) and first.controller is env.raw.robots[0].controller
        env.reset(1)
        second = env._substep_control()
        assert isinstance(second, SubstepControl) and second is not first
        assert second.controller is env.raw.robots[0].controller
        env.raw.robots[0].controller.interpolator_pos = object()
        assert substep_control(env.raw) is None
    finally:
        env.close()
