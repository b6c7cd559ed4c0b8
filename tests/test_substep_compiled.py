"""The compiled control step (lada.sim.substep.CompiledSubsteps, issue 42): numba runs robosuite's
OSC arithmetic and calls MuJoCo's C functions for a control step's substeps, so it must leave
exactly what robosuite's own ``env.step`` leaves: the state and controls bit for bit, and the
controller's, robot's and gripper's attributes (the robot's history buffers included), through
resets, on LIBERO and MimicGen scenes. The Python SubstepControl, which runs where numba or the
MuJoCo library file is missing, must do the same."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import lada.sim.substep as substep  # noqa: E402
import lada.sim.substep_kernel as kernel  # noqa: E402
from lada.sim.base import get_suite, make_env, make_expert  # noqa: E402
from lada.sim.substep import CompiledSubsteps, SubstepControl  # noqa: E402

CONTROLLER = ("ee_pos", "ee_ori_mat", "ee_pos_vel", "ee_ori_vel", "joint_pos", "joint_vel", "J_pos", "J_ori",
              "J_full", "mass_matrix", "torques", "goal_pos", "goal_ori", "new_update")
HISTORY = ("recent_qpos", "recent_actions", "recent_torques", "recent_ee_forcetorques", "recent_ee_pose",
           "recent_ee_vel", "recent_ee_acc")


def _attributes(env) -> dict:
    """Everything robosuite's step leaves beside the state: the controller's quantities, the robot's
    clipped torques and history buffers, the gripper's command."""
    robot = env.raw.robots[0]
    c = robot.controller
    out = {f"controller.{k}": np.array(getattr(c, k)) for k in CONTROLLER}
    out["robot.torques"] = np.array(robot.torques)
    out["gripper.current_action"] = np.array(robot.gripper.current_action)
    for k in HISTORY:
        buf = getattr(robot, k)
        out[f"robot.{k}.current"], out[f"robot.{k}.last"] = np.array(buf.current), np.array(buf.last)
    out["robot.recent_ee_vel_buffer.buf"] = np.array(robot.recent_ee_vel_buffer.buf)
    return out


def _episode(env, expert, init: int, steps: int, robosuite_step: bool) -> tuple[np.ndarray, list[dict], list[bool]]:
    env.reset(init)
    expert.reset(env)
    states, attrs, dones = [], [], []
    for _ in range(steps):
        a = expert.act(env)
        if robosuite_step:
            env.raw.step(a)
            done = env.success()
        else:
            done = env.step(a)
        states.append(np.concatenate([env.get_state(), env.sim.data.ctrl]))
        attrs.append(_attributes(env))
        dones.append(done)
    return np.stack(states), attrs, dones


def _assert_same_episode(env, expert, init: int, steps: int) -> np.ndarray:
    ours, ours_attrs, ours_done = _episode(env, expert, init, steps, robosuite_step=False)
    theirs, theirs_attrs, theirs_done = _episode(env, expert, init, steps, robosuite_step=True)
    np.testing.assert_array_equal(ours, theirs)
    assert ours_done == theirs_done
    for t, (a, b) in enumerate(zip(ours_attrs, theirs_attrs)):
        assert a.keys() == b.keys()
        for k in a:
            # the layouts too: robosuite's kernels are specialised on them (and round accordingly)
            assert a[k].shape == b[k].shape, (t, k)
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"step {t}: {k}")
    assert np.abs(ours[-1] - ours[0]).max() > 1e-3          # the expert did move the scene
    return ours


@pytest.mark.parametrize("suite, steps", [("libero_object", 80), ("Stack_D0", 80)])
def test_the_compiled_step_leaves_exactly_what_robosuites_step_leaves(suite, steps):
    task = get_suite(suite)[0]
    env, expert = make_env(task), make_expert(task)
    try:
        for init in (0, 1):          # the second episode follows a reset of a used env (a new controller)
            _assert_same_episode(env, expert, init, steps)
            assert type(env._substep_control()) is CompiledSubsteps
    finally:
        env.close()


def test_the_python_fallback_leaves_the_same(monkeypatch):
    """Without the compiled kernels (no numba, or no MuJoCo library file) SubstepControl runs,
    and it is the same simulation as the compiled one and robosuite's."""
    task = get_suite("Stack_D0")[0]
    env, expert = make_env(task), make_expert(task)
    try:
        compiled = _assert_same_episode(env, expert, 0, 40)
        monkeypatch.setattr(kernel, "compiled_available", lambda: False)
        env.reset(1)                       # a new controller, so a new substep control is built
        assert type(env._substep_control()) is SubstepControl
        python = _assert_same_episode(env, expert, 0, 40)
        np.testing.assert_array_equal(python, compiled)
    finally:
        env.close()


def test_the_policy_substep_on_a_forwarded_state_equals_the_control_step():
    """``policy_substep`` (the state forwarded by the caller, then mj_step) and ``control_step``
    (mj_step1, the acceleration stage, the control, mj_step2: one position stage fewer) are the
    same simulation; ``substeps(a, 1)`` one at a time equals one call for all."""
    import mujoco

    task = get_suite("libero_object")[0]
    env, expert = make_env(task), make_expert(task)
    try:
        env.reset(0)
        expert.reset(env)
        actions = []
        for _ in range(12):
            actions.append(np.asarray(expert.act(env), dtype=np.float64))
            env.step(actions[-1])
        runs = []
        m, d = env.sim.model._model, env.sim.data._data
        substeps = int(env.raw.control_timestep / env.raw.model_timestep)
        for split in (False, True):
            env.reset(0)
            states = []
            for a in actions:
                control = env._substep_control()
                if split:
                    mujoco.mj_forward(m, d)
                    control.policy_substep(a)
                    mujoco.mj_step(m, d)
                    for _ in range(substeps - 1):
                        control.substeps(a, 1)
                else:
                    control.control_step(a, substeps)
                env.raw.cur_time += env.raw.control_timestep
                env.raw._post_action(a)
                states.append(np.concatenate([env.get_state(), d.ctrl, env.raw.robots[0].recent_ee_forcetorques.current]))
            runs.append(np.stack(states))
        np.testing.assert_array_equal(runs[0], runs[1])
    finally:
        env.close()


def test_the_gathers_keep_numpys_layouts():
    """numpy's ``jacp[:, qv]`` and ``full_m[qv, :][:, qv]`` are Fortran-ordered, and OpenBLAS rounds
    ``np.dot(J_full.T, w)`` differently for the other layout; the compiled update builds the same."""
    task = get_suite("Stack_D0")[0]
    env = make_env(task)
    try:
        env.reset(0)
        env.step(np.zeros(7))
        control = env._substep_control()
        assert isinstance(control, CompiledSubsteps)
        c = control.controller
        c.new_update = True
        c.update()                                 # robosuite's own, on the current state
        theirs = {k: np.array(getattr(c, k), order="K") for k in CONTROLLER[:10]}
        import mujoco

        mujoco.mj_forward(control.m, control.d)
        ours = kernel._compiled_update(control._fns, control._m_addr, control.d._address, control.sid,
                                        control._xpos, control._xmat, control._qpos, control._qvel, control._qM,
                                        control._jacp, control._jacr, control._full_m, control._qp, control._qv)
        for k, v in zip(CONTROLLER[:10], ours):
            np.testing.assert_array_equal(v, theirs[k], err_msg=k)
            assert v.flags.f_contiguous == theirs[k].flags.f_contiguous, k
            assert v.flags.c_contiguous == theirs[k].flags.c_contiguous, k
        assert ours[8].flags.f_contiguous and not ours[8].flags.c_contiguous       # J_full
    finally:
        env.close()


def test_a_wrong_action_size_raises():
    task = get_suite("Stack_D0")[0]
    env = make_env(task)
    try:
        env.reset(0)
        control = env._substep_control()
        with pytest.raises(ValueError, match="invalid action dimension"):
            control.control_step(np.zeros(6), 25)
        with pytest.raises(ValueError, match="invalid action dimension"):
            control.substeps(np.zeros(8), 3)
    finally:
        env.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_the_kernels_call_the_mujoco_library_the_bindings_loaded():
    """ctypes must open the very libmujoco the bindings use (one copy mapped): a second copy would
    have its own globals (plugins, error handlers) and is not what ``mujoco.mj_step`` runs."""
    import mujoco

    assert kernel.compiled_available()
    functions = kernel.mujoco_functions()
    assert functions is not None and functions.shape == (5,) and (functions != 0).all()
    with open("/proc/self/maps") as f:
        paths = {line.split()[-1] for line in f if "libmujoco" in line}
    assert len(paths) == 1, paths
    # and stepping through it is stepping with the bindings
    xml = "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    a, b = mujoco.MjData(model), mujoco.MjData(model)
    a.qvel[:] = b.qvel[:] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    for _ in range(20):
        mujoco.mj_step1(model, a)
        mujoco.mj_step2(model, a)
    import ctypes

    lib = kernel._mujoco_library()
    step1, step2 = lib.mj_step1, lib.mj_step2
    for f in (step1, step2):
        f.argtypes, f.restype = [ctypes.c_void_p, ctypes.c_void_p], None
    for _ in range(20):
        step1(model._address, b._address)
        step2(model._address, b._address)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    assert a.time == b.time > 0
