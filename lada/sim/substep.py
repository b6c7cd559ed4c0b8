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
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np


# np.clip's ufunc, without its Python wrappers (numpy 2's np._core.umath; np.clip where that is absent)
_clip = getattr(getattr(getattr(np, "_core", None), "umath", None), "clip", np.clip)


class SubstepControl:
    """``env._pre_action(action, policy_step=False)`` of a robosuite env with one OSC_POSE arm."""

    def __init__(self, env: Any) -> None:
        from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

        self._opspace, self._orientation_error, self._nullspace = opspace_matrices, orientation_error, nullspace_torques
        robot = env.robots[0]
        c = robot.controller
        self.robot, self.controller, self.gripper = robot, c, robot.gripper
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
    return SubstepControl(env)
