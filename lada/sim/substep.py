"""A physics substep's control, robosuite's arithmetic without robosuite's Python around it.

robosuite runs its controller on every physics substep (25 a control step in LIBERO and MimicGen):
``env._pre_action(action, policy_step=False)`` -> ``SingleArm.control`` -> ``OSC.run_controller``
-> ``update``. That Python was 77 % of a control step here (7.1 of 9.2 ms on ``libero_object``,
7.3 of 9.5 on ``Stack_D0``; the bare ``mj_step1``/``mj_step2`` pairs took 2.1 ms), most of it
per-call overhead: four ``site_name2id`` lookups and four ``mj_jacSite`` calls (the velocity
getters take their own Jacobians), three ``action_limits`` properties that concatenate lists, the
torque limits and the gripper's actuator ids looked up by name, and asserts.

:class:`SubstepControl` does the same arithmetic for a substep that is not a policy step (the goal
is set on the first substep, which stays robosuite's): the same numpy operations on the same
operands in the same order, and robosuite's own numba kernels (``opspace_matrices``,
``orientation_error``, ``nullspace_torques``), so the controls it writes are bit for bit
robosuite's (``tests/test_scene_env.py`` compares whole episodes, controls included). What it
hoists is only what cannot change within an episode: ids, index lists, the actuators' control
ranges. It leaves the controller's and the robot's attributes as robosuite's step leaves them.

It covers the one configuration our envs build: one ``SingleArm`` with one gripper, robosuite's
``OSC_POSE`` controller without interpolators. :func:`substep_control` returns None for anything
else, and the env then keeps robosuite's ``_pre_action``.

:class:`CompiledSubsteps` (issue 42), what our envs run: the same arithmetic again, compiled with
numba, and a control step's later substeps (``mj_step1``, the control, ``mj_step2``, 24 times in
LIBERO and MimicGen) in one call, MuJoCo's C functions called from the compiled loop; the policy
step's substep too, except the goal set, which stays robosuite's ``set_goal``. Bit for bit
robosuite's (``tests/test_substep_compiled.py``, ``tests/test_scene_env.py``). Where numba or the
MuJoCo library file is missing, :class:`SubstepControl` runs instead.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from lada.sim import substep_kernel as _kernel


# np.clip's ufunc, without its Python wrappers (numpy 2's np._core.umath; np.clip where that is absent)
_clip = getattr(getattr(getattr(np, "_core", None), "umath", None), "clip", np.clip)


class SubstepControl:
    """``env._pre_action(action, policy_step=False)`` of a robosuite env with one OSC_POSE arm."""

    def __init__(self, env: Any) -> None:
        from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

        self._opspace, self._orientation_error, self._nullspace = opspace_matrices, orientation_error, nullspace_torques
        robot = env.robots[0]
        c = robot.controller
        self.env, self.robot, self.controller, self.gripper = env, robot, c, robot.gripper
        sim = env.sim
        self.m, self.d = sim.model._model, sim.data._data
        self.sid = sim.model.site_name2id(c.eef_name)
        self.control_dim = c.control_dim
        self.action_dim = env.action_dim
        nv = self.m.nv
        self._jacp, self._jacr = np.zeros((3, nv)), np.zeros((3, nv))
        self._full_m = np.ndarray(shape=(nv, nv), dtype=np.float64, order="C")
        # index arrays of the lists robosuite indexes with (fancy indexing with a list or its array
        # is the same gather)
        self._qp = np.asarray(c.qpos_index, dtype=np.intp)
        self._qv = np.asarray(c.qvel_index, dtype=np.intp)
        self._arm = np.asarray(robot._ref_joint_actuator_indexes, dtype=np.intp)
        self._grip = np.asarray([sim.model.actuator_name2id(a) for a in self.gripper.actuators], dtype=np.intp)
        # SingleArm.torque_limits and Manipulator.grip_action read these from the model each call
        ctrlrange = sim.model.actuator_ctrlrange
        self.torque_low = ctrlrange[self._arm, 0]
        self.torque_high = ctrlrange[self._arm, 1]
        from robosuite.models.grippers.panda_gripper import PandaGripper

        self._panda = type(self.gripper) is PandaGripper and self.gripper.dof == 1
        # its ``np.array([-1.0, 1.0]) * self.speed``: the same product, once
        self._panda_step = np.array([-1.0, 1.0]) * self.gripper.speed if self._panda else None
        grip_range = ctrlrange[self._grip]
        self.grip_bias = 0.5 * (grip_range[:, 1] + grip_range[:, 0])
        self.grip_weight = 0.5 * (grip_range[:, 1] - grip_range[:, 0])
        # Views into MjData's buffers, which live as long as the data (each attribute read of the
        # bindings builds a new view).
        d = self.d
        self._xpos, self._xmat, self._qpos, self._qvel = d.site_xpos, d.site_xmat, d.qpos, d.qvel
        self._qM, self._bias, self._ctrl = d.qM, d.qfrc_bias, d.ctrl

    def __call__(self, action: np.ndarray) -> None:
        if len(action) != self.action_dim:
            raise ValueError(f"environment got invalid action dimension -- expected {self.action_dim}, got {len(action)}")
        m, c, qv, qvel = self.m, self.controller, self._qv, self._qvel
        # OperationalSpaceController.update (the state was forwarded by mj_step1)
        ee_pos = np.array(self._xpos[self.sid])
        ee_ori_mat = np.array(self._xmat[self.sid].reshape([3, 3]))
        jacp, jacr = self._jacp, self._jacr
        # robosuite takes each Jacobian twice (once more inside get_site_xvel*): the same values
        mujoco.mj_jacSite(m, self.d, jacp, jacr, self.sid)
        ee_pos_vel = np.dot(jacp, qvel)
        ee_ori_vel = np.dot(jacr, qvel)
        joint_pos = self._qpos[self._qp]
        joint_vel = qvel[qv]
        J_pos = jacp[:, qv]
        J_ori = jacr[:, qv]
        J_full = np.vstack([J_pos, J_ori])
        mujoco.mj_fullM(m, self._full_m, self._qM)
        mass_matrix = self._full_m[qv, :][:, qv]
        c.ee_pos, c.ee_ori_mat, c.ee_pos_vel, c.ee_ori_vel = ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel
        c.joint_pos, c.joint_vel, c.J_pos, c.J_ori, c.J_full, c.mass_matrix = joint_pos, joint_vel, J_pos, J_ori, J_full, mass_matrix
        # OperationalSpaceController.run_controller, no interpolators
        ori_error = self._orientation_error(np.array(c.goal_ori), ee_ori_mat)
        kp, kd = c.kp, c.kd
        desired_force = np.multiply(np.asarray(c.goal_pos) - ee_pos, kp[0:3]) + np.multiply(-ee_pos_vel, kd[0:3])
        desired_torque = np.multiply(ori_error, kp[3:6]) + np.multiply(-ee_ori_vel, kd[3:6])
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = self._opspace(mass_matrix, J_full, J_pos, J_ori)
        if c.uncoupling:            # robosuite's OSC_POSE default (uncouple_pos_ori)
            decoupled_wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        else:
            decoupled_wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
        torques = np.dot(J_full.T, decoupled_wrench) + self._bias[qv]
        torques += self._nullspace(mass_matrix, nullspace_matrix, c.initial_joint, joint_pos, joint_vel)
        c.torques = torques
        c.new_update = True
        # SingleArm.control after run_controller: clip, gripper, write the arm's controls
        robot = self.robot
        robot.torques = _clip(torques, self.torque_low, self.torque_high)
        g = self.gripper
        if self._panda:                 # PandaGripper.format_action, without its assert and property
            g.current_action = _clip(g.current_action + self._panda_step * np.sign(action[self.control_dim:]), -1.0, 1.0)
            gripper_action = g.current_action
        else:
            gripper_action = g.format_action(action[self.control_dim:])
        self._ctrl[self._grip] = self.grip_bias + self.grip_weight * gripper_action
        self._ctrl[self._arm] = robot.torques

    def control_step(self, action: np.ndarray, substeps: int) -> None:
        """A control step's ``substeps`` physics substeps (``RobosuiteSceneMixin._step_raw`` says
        why this equals robosuite's): forward, the policy step's control, ``mj_step``, then the
        later substeps."""
        mujoco.mj_forward(self.m, self.d)
        self.policy_substep(action)
        mujoco.mj_step(self.m, self.d)
        self.substeps(action, substeps - 1)

    def policy_substep(self, action: np.ndarray) -> None:
        """The control of a policy step's first substep (the goal is set), the state forwarded:
        robosuite's own."""
        self.env._pre_action(action, True)

    def substeps(self, action: np.ndarray, n: int) -> None:
        """``n`` physics substeps after a policy step's first: ``mj_step1``, the control, ``mj_step2``."""
        m, d = self.m, self.d
        for _ in range(n):
            mujoco.mj_step1(m, d)
            self(action)
            mujoco.mj_step2(m, d)


class CompiledSubsteps(SubstepControl):
    """:class:`SubstepControl` compiled (``_compiled_substeps`` and friends, numba): the same
    arithmetic on operands of the same layouts, so bit for bit robosuite's, without a Python call
    per substep. Only for robosuite's ``PandaGripper`` (its command update is compiled too)."""

    def __init__(self, env: Any, functions: np.ndarray) -> None:
        super().__init__(env)
        self._fns = functions
        c, robot, g = self.controller, self.robot, self.gripper
        self._uncoupling = bool(c.uncoupling)
        # the model's address once; the data's is read at each call (d._address), and
        # _substep_control builds a new object for a new MjData anyway
        self._m_addr = self.m._address
        # Robot.get_sensor_measurement's slices of sensordata, looked up by name there on every call
        sm = env.sim.model
        self._sensor = {}
        for key in ("force_ee", "torque_ee"):
            sid = sm.sensor_name2id(g.important_sensors[key])
            start = int(np.sum(sm.sensor_dim[:sid]))
            self._sensor[key] = slice(start, start + int(sm.sensor_dim[sid]))
        self._sensordata = self.d.sensordata
        self._joint_pos_index = np.asarray(robot._ref_joint_pos_indexes)
        self._ones10 = np.ones(10) / 10.0           # SingleArm.control's moving-average kernel

    def _goal(self) -> tuple:
        c = self.controller
        return (np.asarray(c.goal_pos, dtype=np.float64), np.asarray(c.goal_ori, dtype=np.float64),
                np.asarray(c.kp, dtype=np.float64), np.asarray(c.kd, dtype=np.float64),
                np.asarray(c.initial_joint, dtype=np.float64))

    def _actuation(self, action: np.ndarray) -> tuple:
        return (self.torque_low, self.torque_high, self._panda_step,
                np.sign(np.asarray(action[self.control_dim:], dtype=np.float64)),
                np.array(self.gripper.current_action, dtype=np.float64), self.grip_bias, self.grip_weight,
                self._ctrl, self._arm, self._grip)

    def _set_state(self, state: tuple) -> None:
        """What robosuite's ``update`` leaves on the controller (its quantities, in its layouts)."""
        c = self.controller
        (c.ee_pos, c.ee_ori_mat, c.ee_pos_vel, c.ee_ori_vel, c.joint_pos, c.joint_vel,
         c.J_pos, c.J_ori, c.J_full, c.mass_matrix) = state

    def _actuated(self, torques: np.ndarray, clipped: np.ndarray, current_action: np.ndarray) -> None:
        """What ``run_controller`` and ``SingleArm.control`` leave on the controller, robot and gripper."""
        c = self.controller
        c.torques = torques
        c.new_update = True
        self.robot.torques = clipped
        self.gripper.current_action = current_action

    def control_step(self, action: np.ndarray, substeps: int) -> None:
        """:meth:`SubstepControl.control_step` with one forward fewer: robosuite's forward before
        the policy step's control and ``mj_step``'s own forward after it derive the same position-
        and velocity-stage quantities from the same state, so ``mj_step1`` computes them once and
        only the acceleration stage runs twice, before the control (the force-torque sensors the
        robot's history takes, with the previous controls, as robosuite's forward has them) and
        in ``mj_step2`` (with the new controls, as ``mj_step`` has it)."""
        if len(action) != self.action_dim:
            raise ValueError(f"environment got invalid action dimension -- expected {self.action_dim}, got {len(action)}")
        state = _kernel._compiled_begin(self._fns, self._m_addr, self.d._address, self.sid, self._xpos, self._xmat,
                                self._qpos, self._qvel, self._qM, self._jacp, self._jacr, self._full_m, self._qp,
                                self._qv, _kernel._VEL_STAGE)
        self._policy_control(action, state)
        if substeps > 1:
            self._run_substeps(action, substeps - 1, True)
        else:
            mujoco.mj_step2(self.m, self.d)

    def policy_substep(self, action: np.ndarray) -> None:
        """``SingleArm.control(action, policy_step=True)`` on a forwarded state: ``update``
        (compiled; skipped where robosuite skips it, ``new_update`` false), robosuite's own ``set_goal``, the control
        (compiled) from the controller's quantities as ``run_controller`` reads them, then the
        robot's history buffers as robosuite pushes them."""
        if len(action) != self.action_dim:
            raise ValueError(f"environment got invalid action dimension -- expected {self.action_dim}, got {len(action)}")
        self._policy_control(action, _kernel._compiled_update(
            self._fns, self._m_addr, self.d._address, self.sid, self._xpos, self._xmat, self._qpos, self._qvel,
            self._qM, self._jacp, self._jacr, self._full_m, self._qp, self._qv))

    def _policy_control(self, action: np.ndarray, state: tuple) -> None:
        """The policy step's control given ``update``'s quantities of the current state."""
        c = self.controller
        if c.new_update:
            self._set_state(state)
            c.new_update = False
        arm_action = action[:self.control_dim]
        c.set_goal(arm_action)            # its update() is skipped: new_update is false now
        torques, clipped, current_action = _kernel._compiled_control(
            c.ee_pos, c.ee_ori_mat, c.ee_pos_vel, c.ee_ori_vel, c.joint_pos, c.joint_vel, c.J_pos, c.J_ori,
            c.J_full, c.mass_matrix, self._bias[self._qv], *self._goal(), self._uncoupling, *self._actuation(action))
        self._actuated(torques, clipped, current_action)
        self._push_history(action)

    def _push_history(self, action: np.ndarray) -> None:
        """``SingleArm.control``'s pushes on a policy step, the same numpy operations (its
        properties' lookups by name hoisted)."""
        from robosuite.utils.transform_utils import mat2quat

        robot, c, sd = self.robot, self.controller, self._sensordata
        robot.recent_qpos.push(self._qpos[self._joint_pos_index])
        robot.recent_actions.push(action)
        robot.recent_torques.push(robot.torques)
        robot.recent_ee_forcetorques.push(np.concatenate((np.array(sd[self._sensor["force_ee"]]),
                                                          np.array(sd[self._sensor["torque_ee"]]))))
        robot.recent_ee_pose.push(np.concatenate((c.ee_pos, mat2quat(c.ee_ori_mat))))
        robot.recent_ee_vel.push(np.concatenate((c.ee_pos_vel, c.ee_ori_vel)))
        robot.recent_ee_vel_buffer.push(np.concatenate((c.ee_pos_vel, c.ee_ori_vel)))
        diffs = np.vstack([robot.recent_ee_acc.current, robot.control_freq * np.diff(robot.recent_ee_vel_buffer.buf, axis=0)])
        ee_acc = np.array([np.convolve(col, self._ones10, mode="valid")[0] for col in diffs.transpose()])
        robot.recent_ee_acc.push(ee_acc)

    def substeps(self, action: np.ndarray, n: int) -> None:
        if len(action) != self.action_dim:
            raise ValueError(f"environment got invalid action dimension -- expected {self.action_dim}, got {len(action)}")
        if n <= 0:
            return
        self._run_substeps(action, n, False)

    def _run_substeps(self, action: np.ndarray, n: int, finish_first: bool) -> None:
        *state, torques, clipped, current_action = _kernel._compiled_substeps(
            n, finish_first, self._fns, self._m_addr, self.d._address, self.sid, self._xpos, self._xmat, self._qpos,
            self._qvel, self._qM, self._bias, self._jacp, self._jacr, self._full_m, self._qp, self._qv, *self._goal(),
            self._uncoupling, *self._actuation(action))
        self._set_state(tuple(state))
        self._actuated(torques, clipped, current_action)


# robosuite env classes between ours and RobotEnv whose ``_pre_action`` is only
# ``super()._pre_action(action, policy_step=policy_step)`` (LIBERO's BDDL base domain)
PASS_THROUGH_PRE_ACTION = {("libero.libero.envs.bddl_base_domain", "BDDLBaseDomain")}


def substep_control(env: Any) -> SubstepControl | None:
    """A :class:`SubstepControl` for robosuite env ``env``, or None where its configuration is not
    the one it reproduces (then ``env._pre_action`` runs)."""
    try:
        from robosuite.controllers.osc import OperationalSpaceController
        from robosuite.environments.robot_env import RobotEnv
        from robosuite.robots.single_arm import SingleArm
    except ImportError:
        return None
    robots = getattr(env, "robots", None)
    if not isinstance(env, RobotEnv) or not robots or len(robots) != 1:
        return None
    robot = robots[0]
    c = getattr(robot, "controller", None)
    if not isinstance(robot, SingleArm) or type(robot).control is not SingleArm.control:
        return None
    if type(c) is not OperationalSpaceController or c.interpolator_pos is not None or c.interpolator_ori is not None:
        return None
    if not robot.has_gripper or isinstance(robot.gripper, dict):
        return None
    for cls in type(env).__mro__:
        if cls is RobotEnv:
            break
        if "_pre_action" in vars(cls) and (cls.__module__, cls.__qualname__) not in PASS_THROUGH_PRE_ACTION:
            return None
    from robosuite.models.grippers.panda_gripper import PandaGripper

    if _kernel.compiled_available() and type(robot.gripper) is PandaGripper and robot.gripper.dof == 1:
        return CompiledSubsteps(env, _kernel.mujoco_functions())
    return SubstepControl(env)
