"""What every robosuite-backed SimEnv shares (LIBERO and the MimicGen family): the flat MuJoCo
state, the robot's proprioception, the render counter and closing. A subclass provides ``sim``
(robosuite's MjSim), ``raw`` (the robosuite env), ``_env`` (what it closes) and ``_renderer``."""

from __future__ import annotations

import contextlib

import numpy as np

from lada.sim.render import set_flat_state


class RobosuiteSceneMixin:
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
