"""What every robosuite-backed SimEnv shares (LIBERO and the MimicGen family): the flat MuJoCo
state, the robot's proprioception, the render counter and closing. A subclass provides ``sim``
(robosuite's MjSim), ``raw`` (the robosuite env), ``_env`` (what it closes) and ``_renderer``."""

from __future__ import annotations

import contextlib

import numpy as np

from lada.sim.render import set_flat_state


class RobosuiteSceneMixin:
    def _reset_raw(self) -> None:
        """robosuite's reset, then each gripper's command state zeroed, as a freshly built env has it.

        robosuite's gripper models integrate their command (``current_action`` moves by ``speed``
        a step towards the sign of the action) and only set it at construction, so with
        ``hard_reset=False`` an episode began from the previous episode's last gripper command:
        a rollout or recording depended on which episode the worker ran before (after a closed-
        gripper episode the next one's first wait step differed by 0.09 in the flat state). Used
        by every reset, it makes an episode a function of its task, init state and actions."""
        self._env.reset()
        for robot in self.raw.robots:
            grippers = robot.gripper.values() if isinstance(robot.gripper, dict) else [robot.gripper]
            for g in grippers:
                g.current_action = np.zeros(g.dof)

    def _step_raw(self, action: np.ndarray) -> None:
        """One control step of the robosuite env: robosuite 1.4's ``MujocoEnv.step`` less two parts
        whose results nobody reads, bit-for-bit the same simulation (``tests/test_scene_env.py``).

        - robosuite forwards the state before each substep's controller call, and the OSC
          controller's ``update`` forwards the same, unchanged state again before it reads any of
          it. ``mj_forward`` only derives quantities from the state (the solver's warm start is
          written by ``mj_step`` alone), so the first of the two is redundant -- except on the
          first substep, where the controller may skip its update (it has just been built by a
          reset) and the state may have been written since (an init state): that one is kept.
        - The observables (sampled every substep) and the observation dict: our envs run without
          camera observations and read the robot's state from ``sim`` (``robot_state``).
        Together they were a fifth of a step's time (``benchmarks/rollout.py``, ``fast_step_speedup``).
        Callers still get the env's ``_post_action`` bookkeeping, the only place with side effects
        (LIBERO's object-state updates, robosuite's episode termination flag)."""
        env = self.raw
        if env.done:
            raise ValueError("executing action in terminated episode")
        env.timestep += 1
        policy_step = True       # the controller takes a new goal on a policy step's first substep only
        for _ in range(int(env.control_timestep / env.model_timestep)):
            if policy_step:
                env.sim.forward()
            env._pre_action(action, policy_step)
            env.sim.step()
            policy_step = False
        env.cur_time += env.control_timestep
        env._post_action(action)

    @property
    def renders(self) -> int:
        return 0 if self._renderer is None else self._renderer.renders

    def get_state(self) -> np.ndarray:
        return np.asarray(self.sim.get_state().flatten(), dtype=np.float64)

    def set_state(self, state: np.ndarray) -> None:
        set_flat_state(self.sim.model._model, self.sim.data._data, state)

    def robot_state(self) -> np.ndarray:
        """(8,) float32 proprio: eef pos (3), eef axis-angle (3), gripper finger qpos (2) — the OXE LIBERO state."""
        from robosuite.utils.transform_utils import convert_quat, quat2axisangle

        robot = self.raw.robots[0]
        eef = self.sim.data.site_xpos[robot.eef_site_id]
        # Same quantities as robosuite's robot0_eef_pos / robot0_eef_quat observables.
        quat = convert_quat(self.sim.data.get_body_xquat(robot.robot_model.eef_name), to="xyzw")
        grip = self.sim.data.qpos[robot._ref_gripper_joint_pos_indexes]
        return np.concatenate([eef, quat2axisangle(quat), grip]).astype(np.float32)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        with contextlib.suppress(Exception):
            self._env.close()
