"""The experts' low-level controller: OSC_POSE delta actions from privileged poses.

Position: proportional plus a small, clamped integral term — proportional alone stops 2–3 cm
short under OSC (DESIGN.md). Orientation: keep the gripper pointing straight down and turn its
closing axis (measured from the live finger pads) to a target yaw; the closing axis is symmetric
under a half turn, so yaw errors wrap to (-pi/2, pi/2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lada.actions import OSC_POS_SCALE, OSC_ROT_SCALE

OPEN, CLOSE = -1.0, 1.0


def wrap(a: float, period: float) -> float:
    """Angle ``a`` wrapped into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


@dataclass
class ControllerConfig:
    kp: float = 1.0              # fraction of the position error commanded per step
    ki: float = 0.08             # integral gain (per step of accumulated error)
    i_clamp: float = 0.25        # |integral| bound, metre-steps
    kr: float = 0.8              # fraction of the rotation error commanded per step
    max_step: float = 0.05       # m of goal offset per step (1.0 in env units)
    # Far targets: tilt the fingers outward (rad per metre of reach beyond ``tilt_from``) so the
    # wrist stays inside the arm's reach; a straight Panda elbow is a singularity OSC never leaves.
    tilt_gain: float = 0.0
    tilt_from: float = 0.68      # m, horizontal distance from the robot base
    tilt_max: float = 0.5

    def __post_init__(self) -> None:
        if self.kp <= 0 or self.ki < 0 or self.kr <= 0 or self.i_clamp < 0 or not 0 < self.max_step <= OSC_POS_SCALE:
            raise ValueError(f"bad ControllerConfig {self}")


class PoseController:
    """Reads the robot from a :class:`~lada.sim.mimicgen.base_env.MimicGenEnv`; returns (7,) env actions."""

    def __init__(self, cfg: ControllerConfig | None = None) -> None:
        self.cfg = cfg or ControllerConfig()
        self.integral = np.zeros(3)
        self._last_target: np.ndarray | None = None

    def reset(self) -> None:
        self.integral[:] = 0.0
        self._last_target = None

    @staticmethod
    def eef(env) -> np.ndarray:
        return np.array(env.sim.data.site_xpos[env.robots[0].eef_site_id])

    @staticmethod
    def closing_yaw(env) -> float:
        """Yaw of the fingers' closing axis (pad to pad) in the world xy plane."""
        d = env.sim.data
        a = d.geom_xpos[env.sim.model.geom_name2id("gripper0_finger1_pad_collision")]
        b = d.geom_xpos[env.sim.model.geom_name2id("gripper0_finger2_pad_collision")]
        return math.atan2(a[1] - b[1], a[0] - b[0])

    def act(self, env, target: np.ndarray, yaw: float, gripper: float, max_step: float | None = None) -> np.ndarray:
        """One action moving the grip site to ``target`` (3,) with closing-axis yaw ``yaw``."""
        cfg = self.cfg
        target = np.asarray(target, dtype=float)
        if self._last_target is None or np.linalg.norm(target - self._last_target) > 0.02:
            self.integral[:] = 0.0        # a new waypoint: forget the old steady-state error
        self._last_target = target
        err = target - self.eef(env)
        self.integral = np.clip(self.integral + err, -cfg.i_clamp, cfg.i_clamp)
        dpos = cfg.kp * err + cfg.ki * self.integral
        lim = cfg.max_step if max_step is None else max_step
        n = np.linalg.norm(dpos)
        if n > lim:
            dpos *= lim / n
        # orientation: tilt the tool z axis onto -z, and turn the closing axis onto `yaw`
        zc = np.array(env.sim.data.site_xmat[env.robots[0].eef_site_id]).reshape(3, 3)[:, 2]
        z_des = np.array([0.0, 0.0, -1.0])
        if cfg.tilt_gain > 0:
            base = np.array(env.sim.data.get_body_xpos(env.robots[0].robot_model.root_body))
            out = target[:2] - base[:2]
            reach = float(np.linalg.norm(out))
            phi = min(cfg.tilt_max, cfg.tilt_gain * max(0.0, reach - cfg.tilt_from))
            if phi > 0:
                z_des = np.r_[math.sin(phi) * out / reach, -math.cos(phi)]
        axis = np.cross(zc, z_des)
        s = np.linalg.norm(axis)
        tilt = axis / s * math.atan2(s, float(np.dot(zc, z_des))) if s > 1e-9 else np.zeros(3)
        rot = tilt + np.array([0.0, 0.0, wrap(yaw - self.closing_yaw(env), math.pi)])
        out = np.empty(7)
        out[:3] = dpos / OSC_POS_SCALE
        out[3:6] = cfg.kr * rot / OSC_ROT_SCALE
        out[6] = gripper
        return np.clip(out, -1.0, 1.0)
