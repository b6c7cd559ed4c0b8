"""Scripted MimicGen demonstrators from privileged state (object poses), one script per family.

Each script is a generator of OSC_POSE actions built from a few motion primitives (move the hand,
or steer a *carried object* onto a target, open/close, pick with retries). Hand heights refer to
the grip site, which sits between the finger pads (pad bottoms are ~5 mm below it).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterator

import numpy as np

from lada.sim.mimicgen import assets
from lada.sim.mimicgen.control import CLOSE, OPEN, ControllerConfig, PoseController, wrap
from lada.sim.mimicgen.stack import CUBE_HALF

Actions = Iterator[np.ndarray]
Vec = Callable[[], np.ndarray]


def nearest_yaw(current: float, base: float, symmetry: float) -> float:
    """The yaw ``base + k*symmetry`` closest to ``current`` (the closing axis is itself pi-symmetric)."""
    return current + wrap(base - current, min(symmetry, math.pi))


class ScriptedExpert:
    """:class:`lada.sim.base.Expert`: ``reset(env)`` then ``act(env) -> (7,)`` until the script ends (then hold)."""

    def __init__(self, script: Callable[["ScriptedExpert", Any], Actions], ctrl: ControllerConfig | None = None) -> None:
        self._script = script
        self.ctrl = PoseController(ctrl)
        self._gen: Actions | None = None
        self.gripper = OPEN
        self.yaw = 0.0
        self.done = False

    def reset(self, env: Any) -> None:
        self.ctrl.reset()
        self.gripper, self.done = OPEN, False
        self.yaw = PoseController.closing_yaw(env.raw)
        self._gen = self._script(self, env.raw)

    def act(self, env: Any) -> np.ndarray:
        if self._gen is None:
            raise RuntimeError("call reset(env) before act(env)")
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True           # hold still (no integral: it would keep pushing)
            return np.r_[np.zeros(6), self.gripper]

    # --- motion primitives ------------------------------------------------------------------------
    def move(self, env: Any, target: Vec, tol: float = 0.005, max_steps: int = 60,
             carried: Vec | None = None, max_step: float | None = None) -> Actions:
        """Move the hand (or the ``carried`` point, steered through the hand) to ``target()``."""
        for _ in range(max_steps):
            eef = PoseController.eef(env)
            err = target() - (carried() if carried is not None else eef)
            if np.linalg.norm(err) < tol:
                return
            yield self.ctrl.act(env, eef + err, self.yaw, self.gripper, max_step)

    def turn(self, yaw: float, env: Any, steps: int = 0) -> Actions:
        self.yaw = yaw
        hold = PoseController.eef(env)
        for _ in range(steps):
            if abs(wrap(yaw - PoseController.closing_yaw(env), math.pi)) < 0.03:
                return
            yield self.ctrl.act(env, hold, self.yaw, self.gripper)

    def set_gripper(self, env: Any, g: float, steps: int = 10, max_steps: int = 30) -> Actions:
        """Hold still while the fingers move: at least ``steps`` steps, until they stop (thin parts take longer)."""
        self.gripper = g
        hold = PoseController.eef(env)
        idx = env.robots[0]._ref_gripper_joint_pos_indexes
        prev = np.array(env.sim.data.qpos[idx])
        for k in range(max_steps):
            yield self.ctrl.act(env, hold, self.yaw, self.gripper)
            q = np.array(env.sim.data.qpos[idx])
            if k + 1 >= steps and np.abs(q - prev).max() < 2e-4:
                return
            prev = q

    def pick(self, env: Any, obj: str, grasp: Vec, yaw_fn: Callable[[], float], lift_z: float,
             tries: int = 3) -> Actions:
        """Top-down grasp of ``obj`` at the world point ``grasp()``, then lift the hand to ``lift_z``."""
        for _ in range(tries):
            yield from self.set_gripper(env, OPEN, 4)
            yield from self.turn(yaw_fn(), env)
            yield from self.move(env, lambda: grasp() + [0, 0, 0.08], tol=0.015, max_steps=80)
            yield from self.turn(yaw_fn(), env, steps=20)
            yield from self.move(env, lambda: grasp() + [0, 0, 0.03], tol=0.008, max_steps=40)
            yield from self.move(env, grasp, tol=0.004, max_steps=40, max_step=0.02)
            yield from self.set_gripper(env, CLOSE, 10)
            z0 = env.body_pos(obj)[2]
            yield from self.move(env, lambda: np.r_[PoseController.eef(env)[:2], lift_z], tol=0.01, max_steps=50)
            if env.grasping(obj) and env.body_pos(obj)[2] > z0 + 0.02:
                return
        return

    def place(self, env: Any, point: Vec, target: Vec, release_gap: float, wait: int = 8,
              above: float = 0.04) -> Actions:
        """Steer the carried ``point()`` to ``above`` over ``target()``, lower to ``release_gap``, open, back off."""
        yield from self.move(env, lambda: target() + [0, 0, above], tol=0.01, max_steps=80, carried=point)
        yield from self.move(env, lambda: target() + [0, 0, 0.015], tol=0.004, max_steps=50, carried=point)
        yield from self.move(env, lambda: target() + [0, 0, release_gap], tol=0.003, max_steps=40,
                             carried=point, max_step=0.015)
        yield from self.set_gripper(env, OPEN, wait)
        up = PoseController.eef(env) + [0, 0, 0.06]
        yield from self.move(env, lambda: up, tol=0.01, max_steps=30)


# --- family scripts --------------------------------------------------------------------------------
def _stack_pair(ex: ScriptedExpert, env: Any, src: str, dst: str) -> Actions:
    hs, hd = CUBE_HALF[src], CUBE_HALF[dst]
    cur = lambda: PoseController.closing_yaw(env)
    yield from ex.pick(env, src, lambda: env.body_pos(src), lambda: nearest_yaw(cur(), env.body_yaw(src), math.pi / 2),
                       lift_z=env.body_pos(dst)[2] + hd + 2 * hs + 0.08)
    yield from ex.place(env, lambda: env.body_pos(src) - [0, 0, hs], lambda: env.body_pos(dst) + [0, 0, hd], 0.004)


def stack_script(ex: ScriptedExpert, env: Any) -> Actions:
    yield from _stack_pair(ex, env, "cubeA", "cubeB")


def stack_three_script(ex: ScriptedExpert, env: Any) -> Actions:
    yield from _stack_pair(ex, env, "cubeA", "cubeB")
    yield from _stack_pair(ex, env, "cubeC", "cubeA")


def tpa_script(ex: ScriptedExpert, env: Any) -> Actions:
    cur = lambda: PoseController.closing_yaw(env)
    table_z = env.table_offset[2]
    for piece, seat_obj, grasp_h in (("piece1", "base", 0.027), ("piece2", "piece1", 0.024)):
        yield from ex.pick(env, piece, lambda p=piece, h=grasp_h: env.body_pos(p) + [0, 0, h],
                           lambda p=piece: nearest_yaw(cur(), env.body_yaw(p), math.pi / 2), lift_z=table_z + 0.15)
        yield from ex.place(env, lambda p=piece: env.body_pos(p), lambda s=seat_obj: env.site_pos(s, "seat"), 0.004)


def coffee_script(ex: ScriptedExpert, env: Any) -> Actions:
    mach = lambda: env.body_mat("machine")
    local = lambda p: env.body_pos("machine") + mach() @ np.asarray(p, dtype=float)
    hinge_axis_yaw = lambda: env.body_yaw("machine") + math.pi / 2
    cur = lambda: PoseController.closing_yaw(env)
    # 1. pod: grasp near its top with the closing axis along the lid's hinge (clear of lid and column)
    yield from ex.pick(env, "pod", lambda: env.body_pos("pod") + [0, 0, assets.POD_H - 0.012],
                       lambda: nearest_yaw(cur(), hinge_axis_yaw(), math.pi),
                       lift_z=env.body_pos("machine")[2] + assets.CUP_RIM_Z + 0.1)
    # carry the pod over the open lid's top edge (it leans towards the robot), then lower it
    above = assets.LID_HINGE[2] + assets.LID_LEN - assets.CUP_RIM_Z + 0.03
    yield from ex.place(env, lambda: env.body_pos("pod"), lambda: local((0, 0, assets.CUP_RIM_Z + 0.003)), 0.004,
                        wait=10, above=above)
    # 2. lid: closed gripper, come to the front of the open lid, then push along its arc
    yield from ex.set_gripper(env, CLOSE, 6)
    h = np.asarray(assets.LID_HINGE)

    def lid_point(theta: float, along: float, off: float) -> np.ndarray:
        d = np.array([math.cos(theta), 0.0, math.sin(theta)])
        n = np.array([-math.sin(theta), 0.0, math.cos(theta)])
        return local(h + along * d + off * n)

    yield from ex.move(env, lambda: lid_point(assets.LID_OPEN, 0.05, 0.06) + [0, 0, 0.04], tol=0.015, max_steps=80)
    yield from ex.move(env, lambda: lid_point(assets.LID_OPEN, 0.05, 0.03), tol=0.01, max_steps=50)
    for _ in range(120):
        th = env.lid_angle()
        if th < 0.05:
            break
        tgt = lid_point(max(th - 0.4, -0.1), 0.05, 0.012)
        yield ex.ctrl.act(env, tgt, ex.yaw, ex.gripper, 0.02)
    up = PoseController.eef(env) + [0, 0, 0.05]
    yield from ex.move(env, lambda: up, tol=0.01, max_steps=20)


def threading_script(ex: ScriptedExpert, env: Any) -> Actions:
    needle_mat = lambda: env.body_mat("needle")
    grasp = lambda: env.body_pos("needle") + needle_mat() @ np.array([assets.NEEDLE_GRASP_X, 0, assets.NEEDLE_GRASP_Z])
    cur = lambda: PoseController.closing_yaw(env)
    c, axis = env.ring()
    yield from ex.pick(env, "needle", grasp, lambda: nearest_yaw(cur(), env.body_yaw("needle") + math.pi / 2, math.pi),
                       lift_z=c[2] + 0.03)
    tip = lambda: env.site_pos("needle", "tip")

    def align() -> None:
        u = tip() - env.site_pos("needle", "tail")
        err = wrap(math.atan2(-axis[1], -axis[0]) - math.atan2(u[1], u[0]), 2 * math.pi)
        ex.yaw = cur() + err

    pre = c + axis * 0.06
    for target, tol, n in ((pre + [0, 0, 0.02], 0.01, 80), (pre, 0.004, 60), (c - axis * 0.035, 0.004, 80)):
        for _ in range(n):
            align()
            err = target - tip()
            if np.linalg.norm(err) < tol:
                break
            yield ex.ctrl.act(env, PoseController.eef(env) + err, ex.yaw, ex.gripper, 0.02)


def cube_in_box_script(ex: ScriptedExpert, env: Any) -> Actions:
    """Pick the cube, carry it over the box's centre above the rim, lower it vertically to the floor."""
    h = CUBE_HALF["cubeA"]
    floor = lambda: env.body_pos("box") + [0, 0, assets.BOX_FLOOR]
    bottom = lambda: env.body_pos("cubeA") - [0, 0, h]
    rim = assets.BOX_FLOOR + assets.BOX_H
    cur = lambda: PoseController.closing_yaw(env)
    yield from ex.pick(env, "cubeA", lambda: env.body_pos("cubeA"),
                       lambda: nearest_yaw(cur(), env.body_yaw("cubeA"), math.pi / 2),
                       lift_z=env.body_pos("box")[2] + rim + 2 * h + 0.06)
    # over the centre first: place() descends in a straight line, which from the lift height would
    # drag the cube across a wall
    yield from ex.move(env, lambda: floor() + [0, 0, rim + 0.03], tol=0.01, max_steps=80, carried=bottom)
    yield from ex.place(env, bottom, floor, 0.004, above=rim - assets.BOX_FLOOR)


SCRIPTS = {"Stack": stack_script, "CubeInBox": cube_in_box_script, "StackThree": stack_three_script, "ThreePieceAssembly": tpa_script,
           "Coffee": coffee_script, "Threading": threading_script}


# ThreePieceAssembly's pieces reach the table's far corners (0.75+ m from the robot base)
CONTROLLERS = {"ThreePieceAssembly": ControllerConfig(tilt_gain=5.0)}


def make_expert(family: str) -> ScriptedExpert:
    if family not in SCRIPTS:
        raise KeyError(f"no scripted expert for family {family!r}; known: {sorted(SCRIPTS)}")
    return ScriptedExpert(SCRIPTS[family], CONTROLLERS.get(family))
