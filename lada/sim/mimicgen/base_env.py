"""The shared robosuite environment of the MimicGen families and the family registry.

:class:`MimicGenEnv` (a robosuite ``SingleArmEnv``: Panda, OSC_POSE, 20 Hz, table arena) places its
objects from a pending init state instead of a random sampler, so a reset is a pure function of
the init index. Each family module (coffee, stack, ...) subclasses it and registers its class under
the family's name with :func:`register_family`; :class:`lada.sim.mimicgen.sim_env.MimicGenSimEnv`
imports the family modules and looks the class up in :data:`FAMILY_ENVS`.
"""

from __future__ import annotations

import contextlib
import io
import math
from typing import Any, Callable

import numpy as np

from lada.sim.mimicgen.variants import TABLE_TOP, VariantSpec

with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    from robosuite.controllers import load_controller_config
    from robosuite.environments.manipulation.single_arm_env import SingleArmEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.transform_utils import quat2mat

FULL_CAMERA_BACKOFF = 0.45     # m the wide D1 camera sits behind agentview along its view axis


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """(...,) yaw -> (..., 4) MuJoCo wxyz quaternion about +z."""
    yaw = np.asarray(yaw, dtype=float)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)


class MimicGenEnv(SingleArmEnv):
    """Base robosuite env. Subclasses define ``_make_objects() -> dict[name, MujocoObject]`` and ``_check_success``."""

    def __init__(self, spec: VariantSpec, horizon: int = 100_000) -> None:
        self.spec = spec
        self.table_full_size = (0.8, 0.8, 0.05)
        self.table_offset = np.array(TABLE_TOP)
        self.objects: dict[str, Any] = {}
        self._pending: dict[str, np.ndarray] | None = None
        super().__init__(
            robots="Panda", controller_configs=load_controller_config(default_controller="OSC_POSE"),
            initialization_noise=None,            # the joint noise lives in the init-state file
            use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False,
            control_freq=20, horizon=horizon, ignore_done=True, hard_reset=False,
        )

    # --- model -----------------------------------------------------------------------------
    def _make_objects(self) -> dict[str, Any]:
        raise NotImplementedError

    def _load_model(self) -> None:
        super()._load_model()
        self.robots[0].robot_model.set_base_xpos(
            self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0]))
        arena = TableArena(table_full_size=self.table_full_size, table_friction=(1.0, 5e-3, 1e-4),
                           table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        # agentview_full: agentview pulled back along its own view axis (MimicGen's D1 camera
        # widens the view to the larger D1 placement range).
        pos, quat = np.array([0.5, 0.0, 1.35]), np.array([0.653, 0.271, 0.271, 0.653])
        fwd = -quat2mat(np.roll(quat, -1))[:, 2]
        arena.set_camera("agentview_full", pos - FULL_CAMERA_BACKOFF * fwd, quat)
        self.objects = self._make_objects()
        fixed = {p.name for p in self.spec.placements if p.fixed}
        for name, obj in self.objects.items():
            if name in fixed:    # fixtures: planar joints are offsets from a body on the table top
                obj.get_obj().set("pos", f"0 0 {self.table_offset[2]}")
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[self.robots[0].robot_model],
                                      mujoco_objects=list(self.objects.values()))

    def _setup_references(self) -> None:
        super()._setup_references()
        self.body_ids = {n: self.sim.model.body_name2id(o.root_body) for n, o in self.objects.items()}
        self.qpos_addr: dict[str, tuple[int, int]] = {}
        fixed = {p.name for p in self.spec.placements if p.fixed}
        for n, o in self.objects.items():
            # fixtures: the three locked planar joints (consecutive in qpos); others: the free joint
            names = [f"{n}_{j}" for j in ("x", "y", "yaw")] if n in fixed else [o.joints[0]]
            addr = [self.sim.model.get_joint_qpos_addr(j) for j in names]
            lo = addr[0][0] if isinstance(addr[0], tuple) else addr[0]
            hi = addr[-1][1] if isinstance(addr[-1], tuple) else addr[-1] + 1
            if hi - lo != (3 if n in fixed else 7):
                raise RuntimeError(f"{self.spec.name}: joints of {n} are not consecutive in qpos: {addr}")
            self.qpos_addr[n] = (lo, hi)

    # --- reset from an init state ----------------------------------------------------------------
    def set_pending_init(self, init: dict[str, np.ndarray] | None) -> None:
        """One scene: ``pose__<obj>`` (4,) x, y, z, yaw on the table and ``robot_qpos`` (7,)."""
        self._pending = init

    def _reset_internal(self) -> None:
        if self._pending is not None:
            self.robots[0].init_qpos = np.asarray(self._pending["robot_qpos"], dtype=float)
        super()._reset_internal()
        if self._pending is None:
            return
        fixed = {p.name for p in self.spec.placements if p.fixed}
        for p in self.spec.placements:
            x, y, z, yaw = np.asarray(self._pending[f"pose__{p.name}"], dtype=float)
            a, b = self.qpos_addr[p.name]
            if p.name in fixed:
                self.sim.data.qpos[a:b] = [x, y, yaw]
            else:
                self.sim.data.qpos[a:b] = np.concatenate([self.table_offset + [x, y, z], yaw_quat(yaw)])
        self._reset_articulations()
        self.sim.data.qvel[:] = 0.0

    def _reset_articulations(self) -> None:
        """Joints inside objects (the coffee lid) start in their task pose."""

    # --- privileged state (experts, success checks) ----------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_ids[name]])

    def body_mat(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xmat[self.body_ids[name]]).reshape(3, 3)

    def body_yaw(self, name: str) -> float:
        m = self.body_mat(name)
        return math.atan2(m[1, 0], m[0, 0])

    def site_pos(self, obj: str, site: str) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.sim.model.site_name2id(f"{obj}_{site}")])

    def grasping(self, name: str) -> bool:
        return bool(self._check_grasp(gripper=self.robots[0].gripper, object_geoms=self.objects[name]))

    def touching(self, a: str, b: str) -> bool:
        return bool(self.check_contact(self.objects[a], self.objects[b]))

    def reward(self, action: Any = None) -> float:
        return float(self._check_success())


FAMILY_ENVS: dict[str, type[MimicGenEnv]] = {}    # family name -> env class, filled by register_family


def register_family(name: str) -> Callable[[type[MimicGenEnv]], type[MimicGenEnv]]:
    """Class decorator: the robosuite env of the family ``name`` (``VariantSpec.family``)."""
    def register(cls: type[MimicGenEnv]) -> type[MimicGenEnv]:
        if FAMILY_ENVS.setdefault(name, cls) is not cls:
            raise ValueError(f"family {name!r} registered twice: {FAMILY_ENVS[name]} and {cls}")
        return cls
    return register
