"""Non-pick skills for the scripted LIBERO experts: drawers (Open/Close), stove knobs (TurnOn/TurnOff),
hinged doors (Close) and sliding a flat object across the table (Push).

Each skill reads the articulated object's joint from the simulator and finishes when the BDDL
predicate it serves holds (``object_states_dict[name].is_open()`` etc.), so it stops as soon as the
env's own success check would agree. What mattered (DESIGN.md):
- drawer: the handle bar is the handle's only collision part and sits ~1.5 cm in front of the
  drawer face, too close for a finger behind it, so the hand approaches horizontally with the
  fingers above and below the bar, closes and pulls; a drawer is closed by pushing its bar with
  the closed fingertips, palm down;
- knob: grasp the knob's ridge across its short side, then turn the hand 0.7+ rad about the knob's
  axis;
- push: a plate is wider than the open fingers and too thin to grasp by its rim reliably (4/50 on
  libero_goal task 5 as a rim pick), so the closed fingertips go down inside it and drag it by its
  inner rim, along a path planned around the objects on the table (a straight push shoves it into
  the cream cheese in most init states).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.experts import DOWN, Hand
from lada.sim.experts_geom import (FINGER_OPENING, body_boxes, body_points, box_distance,
                                   collision_geoms, geom_corners, hand_clearance, push_path, rot_z,
                                   subtree_bodies, xy_boxes)

PULL = 0.18           # drawer travel commanded (m); the joints stop at 0.16, "open" is past 0.14
TURN = 1.0            # knob turn commanded (rad); "on" is past 0.5 rad, the joint stops at 2.1
TURN_RATE = 0.12      # rad per step of the commanded yaw while turning
REACH = 0.8           # m, grip site from the robot base in xy, low over the table (the arm stalls past it)


class _Phased:
    """Phase bookkeeping shared by the skills: phase name, steps in phase, stall detection."""

    def __init__(self) -> None:
        self.phase, self.t = "plan", 0
        self.prev: np.ndarray | None = None

    def _go(self, phase: str, hand: Hand) -> None:
        self.phase, self.t, self.prev = phase, 0, None
        hand.reset_integral()

    def _stalled(self, hand: Hand, after: int = 8, eps: float = 0.0008) -> bool:
        p = hand.pos()
        moved = np.inf if self.prev is None else np.linalg.norm(p - self.prev)
        self.prev = p
        return self.t > after and moved < eps


def _joint_of(raw: Any, name: str) -> tuple[int, Any]:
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


def _geom_boxes(raw: Any, body: int) -> tuple[np.ndarray, np.ndarray]:
    """Collision geoms (G,) of a body's subtree and their world corners (G, 8, 3)."""
    return body_boxes(raw.sim.model._model, raw.sim.data._data, body)


def _grip_to(hand: Hand, width: float) -> float:
    """Gripper command (-1 open, +1 close, 0 hold) that brings the pad distance to ``width`` (m)."""
    w = hand.opening()
    return 0.0 if abs(w - width) < 0.006 else (1.0 if w > width else -1.0)


class Drawer(_Phased):
    """Open (pull by the handle bar) or close (push) the drawer of ``region`` (a slide joint)."""

    def __init__(self, region: str, want_open: bool) -> None:
        super().__init__()
        self.region, self.want_open = region, want_open
        self.pred = "open" if want_open else "close"

    def _plan(self, raw: Any) -> None:
        m, d = raw.sim.model._model, raw.sim.data._data
        jid, parent = _joint_of(raw, self.region)
        if m.jnt_type[jid] != 2:
            raise NotImplementedError(f"{self.region}: Drawer needs a slide joint, got {m.jnt_type[jid]}")
        ranges = parent.object_properties["articulation"]["default_open_ranges"]
        axis = np.array(d.xaxis[jid])
        # Opening moves the joint towards its open range: that direction, in the world, is the pull.
        self.pull = axis * np.sign(np.mean(ranges))
        geoms, boxes = _geom_boxes(raw, int(m.jnt_bodyid[jid]))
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


class Knob(_Phased):
    """Turn a stove's knob on or off: grasp its ridge, rotate the hand about the knob's axis."""

    def __init__(self, stove: str, want_on: bool) -> None:
        super().__init__()
        self.stove, self.want_on = stove, want_on
        self.pred = "turnon" if want_on else "turnoff"

    def _plan(self, raw: Any, hand: Hand) -> None:
        m, d = raw.sim.model._model, raw.sim.data._data
        jid, _ = _joint_of(raw, self.stove)
        if m.jnt_type[jid] != 3:
            raise NotImplementedError(f"{self.stove}: Knob needs a hinge joint, got type {m.jnt_type[jid]}")
        self.axis_xy = np.array(d.xanchor[jid][:2])
        # Positive joint angle is "on"; the hand turns about the joint axis by the same sign.
        self.sign = (1.0 if self.want_on else -1.0) * float(np.sign(d.xaxis[jid][2]) or 1.0)
        _, boxes = _geom_boxes(raw, int(m.jnt_bodyid[jid]))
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
    jid, parent = _joint_of(raw, region)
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
    _, boxes = _geom_boxes(raw, int(m.jnt_bodyid[jid]))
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


class DoorClose(_Phased):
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
        _, boxes = _geom_boxes(raw, int(m.jnt_bodyid[self.jid]))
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
            self.jid, _ = _joint_of(raw, self.name)
            if m.jnt_type[self.jid] != 3:
                raise NotImplementedError(f"{self.name}: DoorClose needs a hinge joint")
            q = float(d.qpos[m.jnt_qposadr[self.jid]])
            # Closing drives the angle towards 0 (the closed range's end): its sign turns the door.
            self.sign = float(np.sign(-q) or 1.0) * float(np.sign(d.xaxis[self.jid][2]) or 1.0)
            _, boxes = _geom_boxes(raw, int(m.jnt_bodyid[self.jid]))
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


def is_pushable(raw: Any, obj: str, region: str) -> bool:
    """True for ``On(obj, region)`` that :class:`Push` serves: a table region (a site whose parent
    is not an object) and a flat object (< 3 cm tall) wider than the open fingers both ways."""
    if region not in raw.object_sites_dict or obj not in raw.obj_body_id:
        return False
    if raw.object_states_dict[region].parent_name in raw.obj_body_id:
        return False
    pts = body_points(raw.sim.model._model, raw.sim.data._data, int(raw.obj_body_id[obj]))
    ext = pts.max(0) - pts.min(0)
    return bool(ext[2] < 0.03 and ext[:2].min() > FINGER_OPENING)


class Push(_Phased):
    """Slide ``obj`` (a plate) on the table onto ``region``, dragging it by its inner rim.

    The closing axis is chosen once for the hand to clear tall neighbours and held fixed in the
    world for the whole skill. Each leg is re-aimed every step at the object's live position.
    """

    def __init__(self, obj: str, region: str) -> None:
        super().__init__()
        self.obj, self.region = obj, region
        self.path: list[np.ndarray] = []
        self.tries = 0

    def _geometry(self, raw: Any) -> tuple[np.ndarray, np.ndarray]:
        m, d = raw.sim.model._model, raw.sim.data._data
        pts = body_points(m, d, int(raw.obj_body_id[self.obj]))
        return pts, np.array(d.xpos[int(raw.obj_body_id[self.obj])][:2])

    def _plan(self, raw: Any, hand: Hand) -> None:
        m, d = raw.sim.model._model, raw.sim.data._data
        pts, obj_xy = self._geometry(raw)
        self.bottom, self.top = float(pts[:, 2].min()), float(pts[:, 2].max())
        radius = float(np.linalg.norm(pts[:, :2] - obj_xy, axis=1).max())
        others = [n for n in list(raw.objects_dict) + list(raw.fixtures_dict) if n != self.obj]
        corners = [_geom_boxes(raw, int(raw.obj_body_id[n]))[1] for n in others]
        allc = np.concatenate(corners) if corners else np.zeros((0, 8, 3))      # (B, 8, 3)
        # Fly in above whatever lies between the hand and the plate (a bowl beside it catches the
        # fingertips on a straight diagonal descent).
        line = hand.pos()[:2] + np.linspace(0, 1, 20)[:, None] * (obj_xy - hand.pos()[:2])
        flat = np.concatenate([allc[..., :2].min(1), allc[..., :2].max(1)], axis=1)   # (B, 4)
        under = box_distance(line, flat).min(0) < 0.06
        self.z_above = max(self.top + 0.06, float(allc[under][..., 2].max()) + 0.05 if under.any() else 0.0)
        # The path keeps the plate clear of what it would hit and where the arm reaches it low
        # over the table: the hand leads it by ~4 cm, and near full stretch OSC cannot move the
        # hand any way at all.
        boxes = xy_boxes(allc, self.bottom + 0.003, self.top + 0.02)
        goal = np.array(d.site_xpos[m.site(self.region).id][:2])
        base = np.array(d.xpos[m.body("robot0_base").id][:2])
        self.path = push_path(obj_xy, goal, radius + 0.01, boxes, reach=(base, REACH - 0.06))
        # The hand (21 x 8 cm seen from above, its box from 2 cm above the grip site) must clear
        # tall neighbours where it goes down into the plate and all along the push. In libero_goal
        # task 5 a bowl beside the plate and the cabinet behind it leave little room, so the
        # closing axis (one of 12 yaws) and the touch-down point (on the plate's floor) are
        # chosen together: any pair with 1 cm to spare (else the most clearance), the one
        # that turns the wrist least and lands nearest the centre.
        z_push = self.bottom + 0.012
        tall = xy_boxes(allc, z_push + 0.02, z_push + 0.3)
        # Pushing, the hand rides ~4 cm ahead of the plate's centre, at the leading inner rim.
        legs = np.concatenate([obj_xy[None], *[p[None] for p in self.path]])
        centres = np.concatenate([a + np.linspace(0, 1, 8)[1:, None] * (b - a)
                                  + 0.04 * (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
                                  for a, b in zip(legs[:-1], legs[1:])])
        yaws = np.linspace(0, np.pi, 12, endpoint=False)
        ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], -1)
        offsets = np.concatenate([np.zeros((1, 2)), 0.015 * ring, 0.025 * ring])          # (O, 2)
        # On the flat of the floor (the rim slopes up from ~3 cm out), and not ahead of the centre: touching down at
        # the leading rim the fingers ride over it.
        u0 = legs[1] - legs[0]
        offsets = offsets[offsets @ u0 <= 0.3 * np.linalg.norm(offsets, axis=1) * np.linalg.norm(u0) + 1e-12]
        clear = np.minimum(np.stack([hand_clearance((obj_xy + o)[None], yaws, tall) for o in offsets]),
                           hand_clearance(centres, yaws, tall)[None])                   # (O, Y)
        turn = np.abs(np.stack([np.cos(yaws), np.sin(yaws)], -1) @ hand.closing_axis()[:2])   # 1 = none
        ok = clear >= min(0.01, float(clear.max()) - 0.002)
        score = np.where(ok, turn[None] - 5.0 * np.linalg.norm(offsets, axis=1)[:, None], -np.inf)
        o, k = np.unravel_index(int(np.argmax(score)), score.shape)
        self.axis = np.array([np.cos(yaws[k]), np.sin(yaws[k]), 0.0])
        self.touch = offsets[o]                                   # touch-down point - plate centre
        self.clearance = float(clear[o, k])

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            self._plan(raw, hand)
            self._go("above", hand)
        obj_xy = np.array(raw.sim.data.xpos[int(raw.obj_body_id[self.obj])][:2])
        err = self.path[0] - obj_xy
        u = err / max(float(np.linalg.norm(err)), 1e-9)
        axis = self.axis
        z_push = self.bottom + 0.012          # the fingertips just above the plate's floor
        if self.phase == "above":
            tgt = np.array([*(obj_xy + self.touch), self.z_above])
            # Turn the wrist only once over the plate: the 21 cm hand turning on the way in
            # sweeps into tall things (the wine bottle by the start pose).
            over = np.linalg.norm(tgt[:2] - hand.pos()[:2]) < 0.04
            a = hand.action(tgt, axis if over else None, 1.0)
            aligned = abs(float(hand.closing_axis() @ axis)) > 0.99
            if (np.linalg.norm(tgt - hand.pos()) < 0.015 and aligned) or self.t > 80:
                self._go("descend", hand)
            return a, False
        if self.phase == "descend":
            tgt = np.array([*(obj_xy + self.touch), z_push])
            a = hand.action(tgt, axis, 1.0, max_step=0.5)
            if np.linalg.norm(tgt - hand.pos()) < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("push", hand)
            return a, False
        if self.phase == "push":
            dist = float(np.linalg.norm(err))
            if dist < (0.01 if len(self.path) == 1 else 0.03):
                if len(self.path) == 1:
                    self._go("retreat", hand)
                else:
                    self.path.pop(0)
                return hand.action(hand.pos(), axis, 1.0), False
            if np.linalg.norm(hand.pos()[:2] - obj_xy) > 0.065 and self.tries < 2:
                # The fingers rode over the rim (the plate caught on something): lift, re-plan.
                self.tries += 1
                self._go("lift", hand)
            elif self.t > 250:
                self._go("retreat", hand)
            step = err if dist < 0.05 else 0.05 * u
            tgt = np.array([*(hand.pos()[:2] + step), z_push])
            return hand.action(tgt, axis, 1.0, max_step=0.8), False
        if self.phase == "lift":
            tgt = np.array([*hand.pos()[:2], self.top + 0.06])
            if hand.pos()[2] > self.top + 0.04 or self.t > 30:
                self._go("plan", hand)
            return hand.action(tgt, axis, 1.0), False
        tgt = np.array([*hand.pos()[:2], self.top + 0.1])
        return hand.action(tgt, axis, 1.0), self.t > 15
