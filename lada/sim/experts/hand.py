"""The hand the scripted LIBERO skills share: closed-loop Cartesian control of the Panda.

Every skill emits the 7-D OSC_POSE action a policy emits ([-1, 1] = +-5 cm, +-0.5 rad per step;
gripper -1 open, +1 close) through :class:`Hand`. What mattered (DESIGN.md): a small integral term
in the position loop (proportional OSC stops 2-3 cm short), and the gripper's yaw taken from the
live finger pads.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.experts.geom import axis_angle_of, frame

POS_SCALE = 0.05     # OSC_POSE: action 1.0 = 5 cm position delta
ROT_SCALE = 0.5      # OSC_POSE: action 1.0 = 0.5 rad orientation delta
DOWN = np.array([0.0, 0.0, -1.0])
TURN_RATE = 0.12     # rad per step of the commanded yaw while turning (a knob, a carried mug)


class Hand:
    """Closed-loop Cartesian control of the Panda through OSC_POSE deltas (PI on position)."""

    def __init__(self, env: Any) -> None:
        raw = env.raw
        self.sim = raw.sim
        self.robot = raw.robots[0]
        m = self.sim.model
        pads = self.robot.gripper.important_geoms
        self.pad_ids = [m.geom_name2id(pads["left_fingerpad"][0]), m.geom_name2id(pads["right_fingerpad"][0])]
        # The closing axis in the hand frame, from the live finger pads (robust to gripper models).
        rot = self.rot()
        self.close_local = rot.T @ self.closing_axis()
        self.approach_local = np.array([0.0, 0.0, 1.0])   # grip_site z points out of the palm
        self.integral = np.zeros(3)

    def pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robot.eef_site_id])

    def rot(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.robot.eef_site_id]).reshape(3, 3)

    def pads(self) -> np.ndarray:
        return np.array(self.sim.data.geom_xpos[self.pad_ids])   # (2, 3)

    def closing_axis(self) -> np.ndarray:
        d = self.pads()
        v = d[0] - d[1]
        return v / max(np.linalg.norm(v), 1e-9)

    def opening(self) -> float:
        """Distance between the finger pads (m); ~0.0 when closed on nothing."""
        d = self.pads()
        return float(np.linalg.norm(d[0] - d[1]))

    def reset_integral(self) -> None:
        self.integral[:] = 0.0

    def approach_axis(self) -> np.ndarray:
        """World direction the palm points (the grip site's z axis) (3,)."""
        return self.rot() @ self.approach_local

    def action(self, target: np.ndarray, yaw_axis: np.ndarray | None, grip: float,
               max_step: float = 1.0, kp: float = 1.2, ki: float = 0.08,
               approach: np.ndarray = DOWN) -> np.ndarray:
        """OSC_POSE action (7,) moving the grip site to ``target`` (3,), fingers along ``yaw_axis``.

        ``approach`` (3,) is where the palm points: down for table-top grasps, horizontal for a
        drawer handle. The closing axis is ``yaw_axis`` made orthogonal to it.
        """
        err = np.asarray(target, dtype=np.float64) - self.pos()
        self.integral = np.clip(self.integral + err, -0.15, 0.15)
        a_pos = np.clip((kp * err + ki * self.integral) / POS_SCALE, -max_step, max_step)
        rot = self.rot()
        approach = np.asarray(approach, dtype=np.float64)
        u = self.closing_axis() if yaw_axis is None else np.asarray(yaw_axis, dtype=np.float64)
        u = u - approach * (u @ approach) / (approach @ approach)
        if np.linalg.norm(u) < 1e-6:             # live axis along the new approach: any orthogonal one
            u = np.cross(approach, [0.0, 0.0, 1.0] if abs(approach[2]) < 0.9 else [1.0, 0.0, 0.0])
        if u @ self.closing_axis() < 0:          # the fingers are symmetric: take the nearer sign
            u = -u
        desired = frame(u, approach) @ frame(self.close_local, self.approach_local).T
        a_rot = np.clip(axis_angle_of(desired @ rot.T) / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([a_pos, a_rot, [grip]])
