"""Putting an object *into* an enclosure whose ceiling leaves no room for the hand above it.

The microwave of libero_10 task 9 is 14 cm tall inside and the mug 10 cm: a top-down place stops on
the microwave's roof, and a hand holding the rim cannot follow the mug in. So the mug is taken by
its handle from above, turned and set down in front of the opening with the handle pointing out,
then taken by the handle again from the side and slid in through the opening with the hand
outside, set down and let go.

Geometry comes from the enclosure's fixed collision boxes (the door, on its own joint, is left
out): the floor and ceiling over the BDDL region, the one side without a wall (the opening), and
the ceiling's front edge, which the palm must stay behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lada.sim.experts.geom import (FINGER_OPENING, body_boxes, collision_geoms, find_handle, geom_corners,
                                   rot_z, subtree_bodies)
from lada.sim.experts.hand import DOWN, TURN_RATE, Hand
from lada.sim.experts.skill import Phased

SIDE_PITCH = 0.5  # rad the palm points below level in the grasp from the side
HAND_HEIGHT = 0.10  # m of hand above the grip site that a top-down place needs under a ceiling


@dataclass
class Enclosure:
    """An enclosure's opening as seen from a BDDL region inside it (world frame, metres)."""

    inward: np.ndarray    # (2,) horizontal unit vector from the opening into the enclosure
    lateral: np.ndarray   # (2,) horizontal unit vector across the opening
    front: float          # the ceiling's front edge, as a coordinate along ``inward``
    floor: float          # z of the support surface under the region
    ceiling: float        # z of the ceiling's underside
    inside: tuple[float, float]    # the region along ``inward`` (lo, hi)
    across: tuple[float, float]    # the clear span between the side walls along ``lateral``


def enclosure(raw: Any, region: str) -> Enclosure | None:
    """The enclosure around ``region`` (a site of an object with walls and a ceiling), or None."""
    if region not in raw.object_sites_dict:
        return None
    parent = raw.object_states_dict[region].parent_name
    if parent not in raw.obj_body_id:
        return None
    m, d = raw.sim.model._model, raw.sim.data._data
    root = int(raw.obj_body_id[parent])
    bodies = subtree_bodies(m, root)
    moving = [b for b in bodies if b != root and m.body_jntnum[b] > 0]
    if int(m.site_bodyid[m.site(region).id]) != root:
        return None                      # a region that moves (a drawer's): open from above
    fixed = np.setdiff1d(bodies, np.concatenate([subtree_bodies(m, b) for b in moving]) if moving else [])
    geoms = collision_geoms(m, fixed)
    if len(geoms) == 0:
        return None
    boxes = geom_corners(m, d, geoms).reshape(-1, 8, 3)
    lo, hi = boxes.min(1), boxes.max(1)                                      # (G, 3) each
    centre = np.array(d.site_xpos[m.site(region).id])
    mat = np.asarray(d.site_xmat[m.site(region).id]).reshape(3, 3)
    half = np.abs(mat @ np.asarray(raw.object_sites_dict[region].size, dtype=float))
    over = np.all((lo[:, :2] < centre[:2] + half[:2]) & (hi[:, :2] > centre[:2] - half[:2]), axis=1)
    below = over & (hi[:, 2] <= centre[2] + 0.02)
    if not below.any():
        return None
    floor = float(hi[below, 2].max())
    above = over & (lo[:, 2] > floor + 0.03)
    if not above.any():
        return None
    ceiling = float(lo[above, 2].min())
    mid = (floor + ceiling) / 2
    walls = (lo[:, 2] < mid) & (hi[:, 2] > mid)
    dirs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    open_sides = []
    for v in dirs:
        lat = np.array([-v[1], v[0]])
        beyond = (boxes[..., :2] @ v).min(1) > centre[:2] @ v + 0.02       # wholly on that side
        span_lo, span_hi = (boxes[..., :2] @ lat).min(1), (boxes[..., :2] @ lat).max(1)
        c_lat, h_lat = centre[:2] @ lat, half[:2] @ np.abs(lat)
        covers = (span_lo < c_lat) & (span_hi > c_lat) & (span_hi - span_lo > h_lat)
        if not (walls & beyond & covers).any():
            open_sides.append(v)
    if len(open_sides) != 1:
        return None
    inward = -open_sides[0]
    lateral = np.array([-inward[1], inward[0]])
    roof = above & (lo[:, 2] < ceiling + 0.01)
    front = float((boxes[roof][..., :2] @ inward).min())
    # The clear span across the opening: between the inner faces of the side walls.
    c_lat = float(centre[:2] @ lateral)
    side = walls & ((boxes[..., :2] @ inward).max(1) > front + 0.02)
    proj = boxes[side][..., :2] @ lateral                                    # (S, 8)
    left = proj.max(1)[proj.max(1) < c_lat]
    right = proj.min(1)[proj.min(1) > c_lat]
    h_lat = float(half[:2] @ np.abs(lateral))
    across = (float(left.max()) if len(left) else c_lat - h_lat,
              float(right.min()) if len(right) else c_lat + h_lat)
    c_in, h_in = float(centre[:2] @ inward), float(half[:2] @ np.abs(inward))
    return Enclosure(inward, lateral, front, floor, ceiling, (c_in - h_in, c_in + h_in), across)


def needs_side_entry(raw: Any, obj: str, region: str) -> bool:
    """True for ``In(obj, region)`` where the region's ceiling leaves no room for a top-down place
    and the object has a handle to carry it in by."""
    if obj not in raw.obj_body_id:
        return False
    en = enclosure(raw, region)
    if en is None:
        return False
    _, boxes = body_boxes(raw.sim.model._model, raw.sim.data._data, int(raw.obj_body_id[obj]))
    height = float(np.ptp(boxes[..., 2]))
    mask, _ = find_handle(boxes)
    return bool(mask.any()) and en.ceiling - en.floor < height + HAND_HEIGHT


class InsertPlace(Phased):
    """Pick ``obj`` by its handle and put it into ``region`` through the enclosure's opening.

    Two grasps. First the handle from above (the hand's yaw turns the object about it): the
    object is set down on the table in front of the opening with its handle pointing out. Then
    the handle's outer bar from the side, palm level and facing the object: the hand stays wholly
    outside the handle, so only the object goes in. (Taking the handle from the side at once runs
    the 21 cm wide hand into whatever stands behind the handle: the other mug, in task 9.)
    """

    def __init__(self, obj: str, region: str) -> None:
        super().__init__()
        self.obj, self.region = obj, region
        self.tries = 0
        self.out: np.ndarray | None = None

    def _obj(self, raw: Any) -> tuple[np.ndarray, float]:
        """The object's position xy (2,) (what the BDDL check reads) and its lowest z."""
        m, d = raw.sim.model._model, raw.sim.data._data
        body = int(raw.obj_body_id[self.obj])
        return np.array(d.xpos[body][:2]), float(body_boxes(m, d, body)[1][..., 2].min())

    def _handle(self, raw: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The handle's outer bar: its corners (N, 3), the unit handle -> body direction (2,), and
        all the object's boxes (G, 8, 3)."""
        m, d = raw.sim.model._model, raw.sim.data._data
        _, boxes = body_boxes(m, d, int(raw.obj_body_id[self.obj]))
        mask, _ = find_handle(boxes)
        grip = boxes[mask].reshape(-1, 3)
        axis_xy = boxes[~mask][..., :2].reshape(-1, 2).mean(0)
        out = np.linalg.norm(grip[:, :2] - axis_xy, axis=1)
        bar = grip[out > out.max() - 0.015]           # within 1.5 cm of the farthest point
        r = axis_xy - bar[:, :2].mean(0)
        r = r / max(float(np.linalg.norm(r)), 1e-9)
        if float(np.ptp(bar[:, :2] @ np.array([-r[1], r[0]]))) > FINGER_OPENING - 0.004:
            raise NotImplementedError(f"{self.obj}: its handle is too wide to pinch")
        return bar, r, boxes

    def _plan(self, raw: Any) -> None:
        """The first grasp (from above) and the staging place in front of the opening."""
        en = enclosure(raw, self.region)
        assert en is not None, f"{self.region}: no enclosure"
        self.en = en
        bar, r0, boxes = self._handle(raw)
        obj_xy, bottom = self._obj(raw)
        self.grasp = np.array([*bar[:, :2].mean(0), bar[:, 2].max() - 0.012])
        self.u0 = np.array([-r0[1], r0[0], 0.0])
        # The yaw that turns the body along ``inward`` about the grasp, the handle pointing out.
        self.phi = float(np.arctan2(r0[0] * en.inward[1] - r0[1] * en.inward[0], r0 @ en.inward))
        self.turned = 0.0
        a, b = en.across
        self.lat = float(np.clip((a + b) / 2, a + 0.01, b - 0.01))
        far = float(np.abs((boxes.reshape(-1, 3)[:, :2] - obj_xy) @ r0).max())
        self.staging = (en.front - far - 0.03) * en.inward + self.lat * en.lateral
        self.table = bottom
        self.carry_z = float(self.grasp[2] + 0.06)

    def _plan_side(self, raw: Any) -> None:
        """The second grasp (level, from outside the handle) and the place inside."""
        en = self.en
        bar, r, _ = self._handle(raw)
        obj_xy, bottom = self._obj(raw)
        self.r0 = r
        z = float(np.clip((bar[:, 2].min() + bar[:, 2].max()) / 2, bottom + 0.04, bar[:, 2].max() - 0.008))
        xy = bar[:, :2].mean(0) - r * 0.004
        self.side_grasp = np.array([*xy, z])
        self.side_axis = np.array([-r[1], r[0], 0.0])
        reach = float((obj_xy - xy) @ r)                             # grip -> object position
        # As deep as the fingertips (~2 cm ahead of the grip site) stay out from under the
        # ceiling, and no deeper than the region's middle.
        lo, hi = en.inside
        depth = float(np.clip(en.front - 0.02 + reach, lo + 0.01, (lo + hi) / 2))
        self.target = depth * en.inward + self.lat * en.lateral
        self.rise = float(en.floor + 0.015 - bottom)                  # to clear the floor's edge

    def _top(self, hand: Hand, tgt: np.ndarray, grip: float, max_step: float = 1.0) -> np.ndarray:
        return hand.action(tgt, rot_z(self.turned) @ self.u0, grip, max_step=max_step, approach=DOWN)

    def _side_approach(self) -> np.ndarray:
        """Palm direction of the second grasp: towards the body across the handle, pitched down
        (the wrist rides above what stands behind the handle: the other mug, in task 9)."""
        return np.cos(SIDE_PITCH) * np.array([*self.r0, 0.0]) + np.sin(SIDE_PITCH) * DOWN

    def _side(self, hand: Hand, tgt: np.ndarray, grip: float, max_step: float = 1.0) -> np.ndarray:
        return hand.action(tgt, self.side_axis, grip, max_step=max_step, approach=self._side_approach())

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            self._plan(raw)
            self._go("above", hand)
        if self.phase == "above":
            tgt = np.array([*self.grasp[:2], max(self.grasp[2] + 0.08, hand.pos()[2])])
            a = self._top(hand, tgt, -1.0)
            yaw_ok = abs(hand.closing_axis() @ self.u0) > 0.995
            if (np.linalg.norm(tgt[:2] - hand.pos()[:2]) < 0.015 and yaw_ok) or self.t > 80:
                self._go("descend", hand)
            return a, False
        if self.phase == "descend":
            a = self._top(hand, self.grasp, -1.0, max_step=0.6)
            if np.linalg.norm(self.grasp - hand.pos()) < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("close", hand)
            return a, False
        if self.phase == "close":
            a = self._top(hand, self.grasp, 1.0, max_step=0.3)
            if self.t >= 12:
                if hand.opening() > 0.006:
                    self._go("lift", hand)
                else:
                    self.tries += 1
                    self._go("retry" if self.tries < 3 else "failed", hand)
            return a, False
        if self.phase in ("retry", "failed"):
            a = self._top(hand, np.array([*hand.pos()[:2], self.grasp[2] + 0.12]), -1.0)
            if self.t > 15 and self.phase == "retry":
                self._go("plan", hand)
            return a, self.phase == "failed" and self.t > 15
        obj_xy, bottom = self._obj(raw)
        if self.phase == "lift":
            a = self._top(hand, np.array([*self.grasp[:2], self.carry_z]), 1.0)
            if hand.pos()[2] > self.carry_z - 0.01 or self.t > 40:
                self._go("turn", hand)
            return a, False
        if self.phase == "turn":
            self.turned += float(np.clip(self.phi - self.turned, -TURN_RATE, TURN_RATE))
            a = self._top(hand, np.array([*hand.pos()[:2], self.carry_z]), 1.0, max_step=0.4)
            if (abs(self.phi - self.turned) < 1e-6 and self.t > 8) or self.t > 60:
                self._go("carry", hand)
            return a, False
        if self.phase == "carry":
            stage = hand.pos()[:2] + (self.staging - obj_xy)
            a = self._top(hand, np.array([*stage, self.carry_z]), 1.0)
            if np.linalg.norm(self.staging - obj_xy) < 0.01 or self.t > 120:
                self._go("set", hand)
            return a, False
        if self.phase == "set":
            stage = hand.pos()[:2] + (self.staging - obj_xy)
            gap = bottom - self.table
            a = self._top(hand, np.array([*stage, hand.pos()[2] - gap + 0.004]), 1.0, max_step=0.4)
            if gap < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("let_go", hand)
            return a, False
        if self.phase == "let_go":
            a = self._top(hand, hand.pos(), -1.0, max_step=0.2)
            if self.t >= 10:
                self._go("up", hand)
            return a, False
        if self.phase == "up":
            a = self._top(hand, np.array([*hand.pos()[:2], self.carry_z + 0.06]), -1.0)
            if hand.pos()[2] > self.carry_z + 0.04 or self.t > 30:
                self._plan_side(raw)
                self._go("high", hand)
            return a, False
        # -- the second grasp: level, from outside the handle ---------------------------------
        pre = self.side_grasp - self._side_approach() * 0.08
        steer = hand.pos()[:2] + (self.target - obj_xy)
        floor = self.en.floor + 0.015
        if self.phase == "high":               # turn the palm level above the approach point
            tgt = np.array([*pre[:2], max(hand.pos()[2], pre[2] + 0.08)])
            a = self._side(hand, tgt, -1.0)
            ok = hand.approach_axis() @ self._side_approach() > 0.97
            if (np.linalg.norm(tgt - hand.pos()) < 0.02 and ok) or self.t > 80:
                self._go("pre", hand)
            return a, False
        if self.phase == "pre":
            a = self._side(hand, pre, -1.0)
            if np.linalg.norm(pre - hand.pos()) < 0.01 or self.t > 60:
                self._go("reach", hand)
            return a, False
        if self.phase == "reach":
            a = self._side(hand, self.side_grasp, -1.0, max_step=0.5)
            if np.linalg.norm(self.side_grasp - hand.pos()) < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("grip", hand)
            return a, False
        if self.phase == "grip":
            a = self._side(hand, self.side_grasp, 1.0, max_step=0.3)
            if self.t >= 12:
                self._go("raise" if hand.opening() > 0.006 else "failed", hand)
            return a, False
        if self.phase == "raise":
            tgt = np.array([*hand.pos()[:2], self.side_grasp[2] + max(self.rise, 0.0) + 0.01])
            a = self._side(hand, tgt, 1.0, max_step=0.5)
            if bottom > floor - 0.003 or self.t > 40:
                self._go("insert", hand)
            return a, False
        if self.phase == "insert":
            z = hand.pos()[2] - (bottom - floor)
            a = self._side(hand, np.array([*steer, z]), 1.0, max_step=0.4)
            if np.linalg.norm(self.target - obj_xy) < 0.008 or self._stalled(hand) or self.t > 80:
                self._go("lower", hand)
            return a, False
        if self.phase == "lower":
            gap = bottom - self.en.floor
            a = self._side(hand, np.array([*steer, hand.pos()[2] - gap + 0.004]), 1.0, max_step=0.3)
            if gap < 0.006 or self._stalled(hand) or self.t > 40:
                self._go("release", hand)
            return a, False
        if self.phase == "release":
            a = self._side(hand, hand.pos(), -1.0, max_step=0.2)
            if self.t >= 10:
                self._go("withdraw", hand)
            return a, False
        if self.phase == "withdraw":
            if self.out is None:
                self.out = hand.pos() - np.array([*self.en.inward, 0.0]) * 0.10
            a = self._side(hand, self.out, -1.0, max_step=0.5)
            if np.linalg.norm(self.out - hand.pos()) < 0.015 or self.t > 40:
                self._go("retreat", hand)
            return a, False
        return self._side(hand, hand.pos() + [0.0, 0.0, 0.05], -1.0), self.t > 12
