"""Articulated skills for the scripted LIBERO experts: drawers (Open/Close), stove knobs
(TurnOn/TurnOff) and hinged doors (Close).

Each skill reads the articulated object's joint from the simulator and finishes when the BDDL
predicate it serves holds (``object_states_dict[name].is_open()`` etc.), so it stops as soon as the
env's own success check would agree. What mattered (DESIGN.md):
- drawer: the handle bar is the handle's only collision part and sits ~1.5 cm in front of the
  drawer face, too close for a finger behind it, so the hand approaches horizontally with the
  fingers above and below the bar, closes and pulls; a drawer is closed by pushing its bar with
  the closed fingertips, palm down;
- knob: grasp the knob's ridge across its short side, then turn the hand 0.7+ rad about the knob's
  axis.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.experts.geom import (body_boxes, body_points, collision_geoms, geom_corners, rot_z,
                                   subtree_bodies)
from lada.sim.experts.hand import DOWN, TURN_RATE, Hand
from lada.sim.experts.skill import Phased

PULL = 0.18           # drawer travel commanded (m); the joints stop at 0.16, "open" is past 0.14
TURN = 1.0            # knob turn commanded (rad); "on" is past 0.5 rad, the joint stops at 2.1


def joint_of(raw: Any, name: str) -> tuple[int, Any]:
    """(joint id, parent object) of a BDDL articulation argument (a region site or an object)."""
    m = raw.sim.model._model
    if name in raw.object_sites_dict:
        joints = raw.object_sites_dict[name].joints
        parent = raw.get_object(raw.object_states_dict[name].parent_name)
    else:
        parent = raw.get_object(name)
        joints = parent.joints
    if not joints:
        raise ValueError(f"{name}: no articulation joint (joints={joints!r})")
    return int(m.joint(joints[0]).id), parent


def _predicate(raw: Any, name: str, pred: str) -> bool:
    st = raw.object_states_dict[name]
    method = {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[pred]
    return bool(getattr(st, method)())


def geom_boxes(raw: Any, body: int) -> tuple[np.ndarray, np.ndarray]:
    """Collision geoms (G,) of a body's subtree and their world corners (G, 8, 3)."""
    return body_boxes(raw.sim.model._model, raw.sim.data._data, body)


def _grip_to(hand: Hand, width: float) -> float:
    """Gripper command (-1 open, +1 close, 0 hold) that brings the pad distance to ``width`` (m)."""
    w = hand.opening()
    return 0.0 if abs(w - width) < 0.006 else (1.0 if w > width else -1.0)


class Drawer(Phased):
    """Open (pull by the handle bar) or close (push) the drawer of ``region`` (a slide joint)."""

    def __init__(self, region: str, want_open: bool) -> None:
        super().__init__()
        self.region, self.want_open = region, want_open
        self.pred = "open" if want_open else "close"

    def _plan(self, raw: Any) -> None:
        m, d = raw.sim.model._model, raw.sim.data._data
        jid, parent = joint_of(raw, self.region)
        if m.jnt_type[jid] != 2:
            raise NotImplementedError(f"{self.region}: Drawer needs a slide joint, got {m.jnt_type[jid]}")
        ranges = parent.object_properties["articulation"]["default_open_ranges"]
        axis = np.array(d.xaxis[jid])
        # Opening moves the joint towards its open range: that direction, in the world, is the pull.
        self.pull = axis * np.sign(np.mean(ranges))
        geoms, boxes = geom_boxes(raw, int(m.jnt_bodyid[jid]))
        front = (boxes @ self.pull).max(axis=1)                  # (G,) how far each part sticks out
        bar = boxes[int(np.argmax(front))]                        # the handle bar: the frontmost part
        self.bar = (bar.max(0) + bar.min(0)) / 2
        self.bar_front = float(front.max())
        side = np.cross([0.0, 0.0, 1.0], self.pull)
        long_side = np.ptp(bar @ side) >= np.ptp(bar[:, 2])
        # Fingers close across the bar's short extent: vertical for a horizontal bar.
        self.close_axis = np.array([0.0, 0.0, 1.0]) if long_side else side
        self.side = side
        # Closing a low drawer palm down, the forearm comes to rest on the cabinet's top before the
        # drawer is shut (libero_10 task 3, the bottom drawer, ~18 cm below the top). Tilting the
        # palm ~35 degrees towards the cabinet keeps the wrist and forearm out in front of it
        # (0.4-1.0 rad all close it; a level palm instead runs the wrist into the wine rack).
        top = float(body_points(m, d, m.body(parent.root_body).id)[:, 2].max())
        tilt = 0.6 if top - float(self.bar[2]) > 0.15 else 0.0
        self.push_approach = np.cos(tilt) * DOWN - np.sin(tilt) * self.pull

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            if _predicate(raw, self.region, self.pred):
                return hand.action(hand.pos(), None, -1.0), True
            self._plan(raw)
            self._go("high" if self.want_open else "above", hand)
        return (self._open if self.want_open else self._close)(raw, hand)

    def _open(self, raw: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        inward = -self.pull
        pre = self.bar + self.pull * 0.10
        grasp = self.bar + inward * 0.004
        # Fingers only as wide as the bar needs: fully open, the lower one would hit the table.
        width = 0.045
        if self.phase == "high":             # turn the palm horizontal well above the scene
            tgt = np.array([*pre[:2], max(hand.pos()[2], pre[2] + 0.06)])
            a = hand.action(tgt, self.close_axis, _grip_to(hand, width), approach=inward)
            ok = hand.approach_axis() @ inward > 0.97
            if (np.linalg.norm(tgt - hand.pos()) < 0.02 and ok) or self.t > 80:
                self._go("pre", hand)
            return a, False
        if self.phase == "pre":
            a = hand.action(pre, self.close_axis, _grip_to(hand, width), approach=inward)
            if np.linalg.norm(pre - hand.pos()) < 0.01 or self.t > 60:
                self._go("insert", hand)
            return a, False
        if self.phase == "insert":
            a = hand.action(grasp, self.close_axis, 0.0, max_step=0.5, approach=inward)
            if np.linalg.norm(grasp - hand.pos()) < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("grip", hand)
            return a, False
        if self.phase == "grip":
            a = hand.action(grasp, self.close_axis, 1.0, max_step=0.3, approach=inward)
            if self.t >= 10:
                self._go("pull", hand)
            return a, False
        if self.phase == "pull":
            tgt = grasp + self.pull * PULL
            a = hand.action(tgt, self.close_axis, 1.0, max_step=0.5, approach=inward)
            if _predicate(raw, self.region, "open") and self.t > 5 or self.t > 80:
                self._go("release", hand)
            return a, False
        if self.phase == "release":
            a = hand.action(hand.pos(), self.close_axis, -1.0, max_step=0.2, approach=inward)
            if self.t >= 8:
                self._go("back", hand)
            return a, False
        tgt = hand.pos() + self.pull * 0.03 + np.array([0.0, 0.0, 0.02])
        a = hand.action(tgt, self.close_axis, -1.0, approach=inward)
        return a, self.t > 10

    def _close(self, raw: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        # Closed fingertips, palm down, in front of the bar; the hand's long side along the face.
        # The grip site rides 1.2 cm above the bar's centre (the fingertips still reach the bar),
        # which keeps the forearm above the cabinet's top on low drawers.
        face = self.bar + self.pull * 0.03 + np.array([0.0, 0.0, 0.012])
        if self.phase == "above":
            tgt = np.array([*face[:2], max(hand.pos()[2], self.bar[2] + 0.10)])
            a = hand.action(tgt, self.side, 1.0, approach=self.push_approach)
            if np.linalg.norm(tgt - hand.pos()) < 0.015 or self.t > 80:
                self._go("down", hand)
            return a, False
        if self.phase == "down":
            a = hand.action(face, self.side, 1.0, max_step=0.6, approach=self.push_approach)
            if np.linalg.norm(face - hand.pos()) < 0.008 or self._stalled(hand) or self.t > 50:
                self._go("push", hand)
            return a, False
        if self.phase == "push":
            tgt = hand.pos() - self.pull * 0.04
            tgt[2] = face[2]
            a = hand.action(tgt, self.side, 1.0, max_step=0.6, ki=0.0, approach=self.push_approach)
            if (_predicate(raw, self.region, "close") and self.t > 3) or self.t > 80:
                self._go("back", hand)
            return a, False
        tgt = hand.pos() + self.pull * 0.02 + np.array([0.0, 0.0, 0.04])
        return hand.action(tgt, self.side, 1.0, approach=self.push_approach), self.t > 10


class Knob(Phased):
    """Turn a stove's knob on or off: grasp its ridge, rotate the hand about the knob's axis."""

    def __init__(self, stove: str, want_on: bool) -> None:
        super().__init__()
        self.stove, self.want_on = stove, want_on
        self.pred = "turnon" if want_on else "turnoff"

    def _plan(self, raw: Any, hand: Hand) -> None:
        m, d = raw.sim.model._model, raw.sim.data._data
        jid, _ = joint_of(raw, self.stove)
        if m.jnt_type[jid] != 3:
            raise NotImplementedError(f"{self.stove}: Knob needs a hinge joint, got type {m.jnt_type[jid]}")
        self.axis_xy = np.array(d.xanchor[jid][:2])
        # Positive joint angle is "on"; the hand turns about the joint axis by the same sign.
        self.sign = (1.0 if self.want_on else -1.0) * float(np.sign(d.xaxis[jid][2]) or 1.0)
        _, boxes = geom_boxes(raw, int(m.jnt_bodyid[jid]))
        tops = boxes[:, :, 2].max(axis=1)
        ridge = boxes[tops > tops.max() - 0.02].reshape(-1, 3)   # the raised grip, not the flat disk
        xy = ridge[:, :2] - ridge[:, :2].mean(0)
        _, _, vt = np.linalg.svd(xy, full_matrices=False)
        long = np.array([*vt[0], 0.0])
        u = np.cross([0.0, 0.0, 1.0], long)                        # close across the ridge
        lo, hi = ridge.min(0), ridge.max(0)
        self.grasp = np.array([*((lo[:2] + hi[:2]) / 2), hi[2] - 0.012])
        self.u0 = u if u @ hand.closing_axis() >= 0 else -u
        self.turned = 0.0

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            if _predicate(raw, self.stove, self.pred):
                return hand.action(hand.pos(), None, -1.0), True
            self._plan(raw, hand)
            self._go("above", hand)
        if self.phase == "above":
            tgt = self.grasp + np.array([0.0, 0.0, 0.08])
            a = hand.action(tgt, self.u0, -1.0)
            yaw_ok = abs(hand.closing_axis() @ self.u0) > 0.995
            if (np.linalg.norm(tgt - hand.pos()) < 0.012 and yaw_ok) or self.t > 80:
                self._go("descend", hand)
            return a, False
        if self.phase == "descend":
            a = hand.action(self.grasp, self.u0, -1.0, max_step=0.5)
            if np.linalg.norm(self.grasp - hand.pos()) < 0.005 or self._stalled(hand) or self.t > 50:
                self._go("grip", hand)
            return a, False
        if self.phase == "grip":
            a = hand.action(self.grasp, self.u0, 1.0, max_step=0.3)
            if self.t >= 10:
                self._go("turn", hand)
            return a, False
        if self.phase == "turn":
            self.turned = min(TURN, self.turned + TURN_RATE)
            u = rot_z(self.sign * self.turned) @ self.u0
            # Hold the grip over the knob's axis so turning does not drag the knob sideways.
            arm = rot_z(self.sign * self.turned)[:2, :2] @ (self.grasp[:2] - self.axis_xy)
            tgt = np.array([*(self.axis_xy + arm), self.grasp[2]])
            a = self._turn_action(hand, tgt, u)
            if (_predicate(raw, self.stove, self.pred) and self.turned >= TURN) or self.t > 60:
                self._go("release", hand)
            return a, False
        if self.phase == "release":
            u = rot_z(self.sign * self.turned) @ self.u0
            a = self._turn_action(hand, hand.pos(), u, grip=-1.0)
            if self.t >= 8:
                self._go("retreat", hand)
            return a, False
        u = rot_z(self.sign * self.turned) @ self.u0
        a = self._turn_action(hand, np.array([*hand.pos()[:2], self.grasp[2] + 0.1]), u, grip=-1.0)
        return a, self.t > 12

    @staticmethod
    def _turn_action(hand: Hand, tgt: np.ndarray, u: np.ndarray, grip: float = 1.0) -> np.ndarray:
        return hand.action(tgt, u, grip, max_step=0.4, approach=DOWN)


def drawer_place_xy(raw: Any, region: str, obj_pts: np.ndarray, site_xyz: np.ndarray,
                    site: Any) -> np.ndarray | None:
    """Where to put an object in an open drawer's region so it clears the cabinet above (2,), or None.

    The region's centre can sit under the cabinet's housing even with the drawer open, so the
    object is moved along the pull direction into the part of the drawer clear of the housing, but
    no further than the region's box (the BDDL ``In`` check treats the object as its centre point).
    """
    m, d = raw.sim.model._model, raw.sim.data._data
    jid, parent = joint_of(raw, region)
    if m.jnt_type[jid] != 2:
        return None
    ranges = parent.object_properties["articulation"]["default_open_ranges"]
    pull = np.array(d.xaxis[jid]) * np.sign(np.mean(ranges))
    drawer = set(subtree_bodies(m, int(m.jnt_bodyid[jid])).tolist())
    root = raw.obj_body_id[raw.object_states_dict[region].parent_name]
    geoms = [g for g in collision_geoms(m, subtree_bodies(m, root)) if int(m.geom_bodyid[g]) not in drawer]
    housing = geom_corners(m, d, np.array(geoms, dtype=int))
    obj_h = float(np.ptp(obj_pts[:, 2]))
    above = housing[(housing[:, 2] > site_xyz[2] + 0.005) & (housing[:, 2] < site_xyz[2] + obj_h + 0.08)]
    if len(above) == 0:
        return None
    front = float((above @ pull).max())
    half = float(np.ptp(obj_pts @ pull)) / 2
    along = float(site_xyz @ pull)
    # The drawer's inside, along the pull: between the inner faces of its front and back walls
    # (the boards that rise above its floor). An object lowered from above must also clear the
    # housing's front, so it is centred in [max(back wall, housing front), front wall]: resting
    # on the front wall it tilts, and its far rim then stops the drawer under the housing.
    _, boxes = geom_boxes(raw, int(m.jnt_bodyid[jid]))
    proj = boxes @ pull                                                    # (G, 8)
    floor = int(np.argmin(boxes[:, :, 2].max(axis=1)))                    # the lowest-topped board
    floor_top, floor_mid = float(boxes[floor, :, 2].max()), float(proj[floor].mean())
    # Boards across the pull (not the side walls), rising above the floor.
    walls = (boxes[:, :, 2].max(axis=1) > floor_top + 0.01) & (np.ptp(proj, axis=1) < 0.5 * np.ptp(proj[floor]))
    fronts = walls & (proj.mean(axis=1) > floor_mid)
    backs = walls & (proj.mean(axis=1) < floor_mid)
    front_wall = float(proj[fronts].min()) if fronts.any() else float(proj[floor].max())
    back_wall = float(proj[backs].max()) if backs.any() else float(proj[floor].min())
    lo = max(back_wall, front)
    want = (lo + front_wall) / 2 if front_wall - lo >= 2 * half - 0.01 else front + half + 0.005
    site_mat = np.asarray(d.site_xmat[m.site(region).id]).reshape(3, 3)
    size = np.abs(site_mat @ np.asarray(site.size, dtype=float))        # as SiteObject.in_box sizes it
    reach = float(np.abs(size @ np.abs(pull))) - 0.01                    # stay inside the region box
    shift = float(np.clip(want - along, -reach, reach))
    return (site_xyz + pull * shift)[:2]


class DoorClose(Phased):
    """Close a hinged door (the microwave's) by pushing its outside face along its arc.

    The closed fingertips sit against the door's outside face some 13 cm from the hinge (clear of
    the handle at the free end) and the push point is re-aimed every step from the live door angle.
    """

    RADIUS = 0.13

    def __init__(self, name: str) -> None:
        super().__init__()
        self.name = name

    def _door(self, raw: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hinge xy (2,), unit door direction from the hinge (2,), unit closing tangent (2,)."""
        m, d = raw.sim.model._model, raw.sim.data._data
        hinge = np.array(d.xanchor[self.jid][:2])
        _, boxes = geom_boxes(raw, int(m.jnt_bodyid[self.jid]))
        spans = np.ptp(boxes[:, :, :2] @ np.array([[1.0, 1.0], [1.0, -1.0]]).T, axis=1).sum(axis=1)   # (G,)
        slab = boxes[int(np.argmax(spans))]
        c = (slab.max(0) + slab.min(0))[:2] / 2 - hinge              # the door's largest part
        e = c / max(np.linalg.norm(c), 1e-9)
        t = self.sign * np.array([-e[1], e[0]])                       # direction the free end must move
        return hinge, e, t

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            if _predicate(raw, self.name, "close"):
                return hand.action(hand.pos(), None, 1.0), True
            m, d = raw.sim.model._model, raw.sim.data._data
            self.jid, _ = joint_of(raw, self.name)
            if m.jnt_type[self.jid] != 3:
                raise NotImplementedError(f"{self.name}: DoorClose needs a hinge joint")
            q = float(d.qpos[m.jnt_qposadr[self.jid]])
            # Closing drives the angle towards 0 (the closed range's end): its sign turns the door.
            self.sign = float(np.sign(-q) or 1.0) * float(np.sign(d.xaxis[self.jid][2]) or 1.0)
            _, boxes = geom_boxes(raw, int(m.jnt_bodyid[self.jid]))
            self.z = float((boxes[:, :, 2].max() + boxes[:, :, 2].min()) / 2)
            self._go("above", hand)
        hinge, e, t = self._door(raw)
        contact = hinge + e * self.RADIUS - t * 0.035                  # outside the face, not touching
        if self.phase == "above":
            tgt = np.array([*contact, max(hand.pos()[2], self.z + 0.15)])
            a = hand.action(tgt, np.array([*e, 0.0]), 1.0)
            if np.linalg.norm(tgt - hand.pos()) < 0.015 or self.t > 80:
                self._go("down", hand)
            return a, False
        if self.phase == "down":
            tgt = np.array([*contact, self.z])
            a = hand.action(tgt, np.array([*e, 0.0]), 1.0, max_step=0.6)
            if np.linalg.norm(tgt - hand.pos()) < 0.01 or self._stalled(hand) or self.t > 50:
                self._go("push", hand)
            return a, False
        if self.phase == "push":
            tgt = np.array([*(hinge + e * self.RADIUS + t * 0.03), self.z])
            a = hand.action(tgt, np.array([*e, 0.0]), 1.0, max_step=0.6, ki=0.0)
            if (_predicate(raw, self.name, "close") and self.t > 3) or self.t > 120:
                self._go("back", hand)
            return a, False
        tgt = np.array([*(hand.pos()[:2] - t * 0.03), self.z + 0.08])
        return hand.action(tgt, None, 1.0), self.t > 12
