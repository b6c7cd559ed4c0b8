"""Pick and place for the scripted LIBERO experts: ``On``/``In`` an object or a region.

What mattered (DESIGN.md): the gripper pointing down with yaw taken from the live finger pads,
grasps scored against neighbouring objects, and steering the carried object, not the hand, onto
the target. Objects too wide for the fingers are taken by the rim when open-topped (bowls, mugs)
and by the handle when lidded (moka pots: a rim grasp slips); the hand flies in above tall
neighbours; and objects put on one region (two pots on a stove) get side-by-side slots in it. An
object put in an open drawer goes where it clears the cabinet above
(:func:`lada.sim.experts.articulated.drawer_place_xy`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.experts.articulated import drawer_place_xy
from lada.sim.experts.geom import (FINGER_OPENING, body_boxes, body_points, find_handle,
                                   grasp_candidates, segment_distance)
from lada.sim.experts.hand import Hand
from lada.sim.experts.skill import Phased


def _body_id(raw: Any, name: str) -> int:
    return int(raw.obj_body_id[name])


def _scene_points(raw: Any, exclude: set[str]) -> np.ndarray:
    m, d = raw.sim.model._model, raw.sim.data._data
    pts = [body_points(m, d, _body_id(raw, n)) for n in list(raw.objects_dict) + list(raw.fixtures_dict)
           if n not in exclude]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


class PickPlace(Phased):
    """Pick ``obj`` and put it on/in ``target`` (an object or a region site).

    ``slot`` = (k, n): the k-th of n objects put on the same region (two moka pots on one stove),
    spread along the region's longer side so that the second does not land on the first.
    """

    def __init__(self, obj: str, target: str, slot: tuple[int, int] = (0, 1)) -> None:
        super().__init__()
        self.obj, self.target, self.slot = obj, target, slot
        self.tries = 0

    # -- privileged geometry -------------------------------------------------------------
    def _obj_points(self, raw: Any) -> np.ndarray:
        return body_points(raw.sim.model._model, raw.sim.data._data, _body_id(raw, self.obj))

    def _target(self, raw: Any) -> tuple[np.ndarray, float, float]:
        """Target xy (2,), the support surface z under it, and the highest z near it (for clearance)."""
        m, d = raw.sim.model._model, raw.sim.data._data
        if self.target in raw.object_sites_dict:
            site_id = m.site(self.target).id
            xyz = np.array(d.site_xpos[site_id])
            parent = raw.object_states_dict[self.target].parent_name
            pts = body_points(m, d, _body_id(raw, parent)) if parent in raw.obj_body_id else np.zeros((0, 3))
            near = pts[np.linalg.norm(pts[:, :2] - xyz[:2], axis=1) < 0.05] if len(pts) else pts
            # The support is the highest collision surface near the site but not above it (a drawer's
            # floor, not the cabinet's top board).
            below = near[near[:, 2] <= xyz[2] + 0.02] if len(near) else near
            surface = float(below[:, 2].max()) if len(below) else float(xyz[2])
            # Clearance: the whole parent (basket walls), or the carried object knocks it away.
            top = float(pts[:, 2].max()) if len(pts) else surface
            site = raw.object_sites_dict[self.target]
            if getattr(site, "joints", None) and parent in raw.obj_body_id:
                xy_in = drawer_place_xy(raw, self.target, self._obj_points(raw), xyz, site)
                if xy_in is not None:
                    return xy_in, surface, max(top, surface)
            return xyz[:2] + self._slot_offset(raw, site, pts), surface, max(top, surface)
        pos = np.array(d.xpos[_body_id(raw, self.target)])
        pts = body_points(m, d, _body_id(raw, self.target))
        near = pts[np.linalg.norm(pts[:, :2] - pos[:2], axis=1) < 0.03]
        surface = float(near[:, 2].max()) if len(near) else float(pos[2])
        return pos[:2], surface, float(pts[:, 2].max()) if len(pts) else surface

    def _slot_offset(self, raw: Any, site: Any, parent_pts: np.ndarray) -> np.ndarray:
        """xy offset (2,) of this object's slot from the region's centre; zero for a lone object."""
        k, n = self.slot
        if n == 1:
            return np.zeros(2)
        m, d = raw.sim.model._model, raw.sim.data._data
        half = np.abs(np.asarray(d.site_xmat[m.site(self.target).id]).reshape(3, 3)
                      @ np.asarray(site.size, dtype=float))[:2]                      # (2,)
        # The longer side of the region, else of the object it lies on (a square stove region).
        ext = np.ptp(parent_pts[:, :2], axis=0) if len(parent_pts) else np.ones(2)
        axis = int(np.argmax(half)) if abs(half[0] - half[1]) > 1e-6 else int(np.argmax(ext))
        # ~10 cm apart (a moka pot is 8 cm across), ending 2.5 cm inside the region's edges:
        # the BDDL check treats each object as its centre point.
        spacing = min(0.10, 2 * (half[axis] - 0.025) / (n - 1))
        out = np.zeros(2)
        out[axis] = (k - (n - 1) / 2) * spacing
        return out

    def _plan_grasp(self, raw: Any, hand: Hand) -> None:
        pts = self._obj_points(raw)
        others = _scene_points(raw, {self.obj})
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        height = top - bottom
        # Per-shape grasp height: ~3 cm below the top of tall things, ~1.2 cm above the floor of thin ones.
        grasp_z = max(bottom + min(0.012, height / 2), top - 0.03)
        best = grasp_candidates(pts, others, grasp_z)[0]
        _, yaw, centre, width = best
        handle = None
        if width > FINGER_OPENING - 0.004:
            handle = self._handle_grasp(raw, others)
        if handle is not None:
            # Too wide, and lidded (a moka pot): pinch its handle across its thin side.
            centre, yaw = handle
            self.rim = False
        elif width > FINGER_OPENING - 0.004:
            # Wider than the opening (bowls): grasp the rim wall, closing radially.
            centre_xy = (pts[:, :2].max(0) + pts[:, :2].min(0)) / 2
            radius = float(np.min((pts[:, :2].max(0) - pts[:, :2].min(0)) / 2))
            dirs = [np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
            def clutter(dv: np.ndarray) -> float:
                p = centre_xy + dv * (radius - 0.012)
                return float((np.linalg.norm(others[:, :2] - p, axis=1) < 0.06).sum()) if len(others) else 0.0
            dv = min(dirs, key=lambda dv: (clutter(dv), -dv @ np.array([-1.0, 0.0])))
            centre = np.array([*(centre_xy + dv * (radius - 0.012)), top - 0.015])
            yaw = float(np.arctan2(dv[1], dv[0]))
            self.rim = True
        else:
            self.rim = False
        self.grasp = centre
        self.yaw_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        # Fly in above anything tall beside the way to the grasp: a straight diagonal to 8 cm above a
        # flat box sweeps the open fingers through the milk carton next to it (libero_10 task 1)
        # and knocks it over onto the box. Only movable objects count: over a fixture (the open
        # drawer beside the bowl in libero_goal task 3) the hand could not come down again.
        loose = _scene_points(raw, {self.obj, *raw.fixtures_dict})
        near = segment_distance(loose[:, :2], hand.pos()[:2], centre[:2]) < 0.07 if len(loose) else []
        self.z_above = max(centre[2] + 0.08, float(loose[near, 2].max()) + 0.04 if np.any(near) else 0.0)

    def _handle_grasp(self, raw: Any, others: np.ndarray) -> tuple[np.ndarray, float] | None:
        """(grasp centre (3,), yaw) on the handle of a lidded object, or None (no handle, open top)."""
        _, boxes = body_boxes(raw.sim.model._model, raw.sim.data._data, _body_id(raw, self.obj))
        mask, open_top = find_handle(boxes)
        if open_top or not mask.any():
            return None
        grip = boxes[mask].reshape(-1, 3)
        # The fingers must clear the body as well as the neighbours.
        avoid = np.concatenate([others, boxes[~mask].reshape(-1, 3)])
        _, yaw, centre, width = grasp_candidates(grip, avoid, float(grip[:, 2].max()) - 0.012)[0]
        return (centre, yaw) if width < FINGER_OPENING - 0.004 else None

    # -- the state machine ---------------------------------------------------------------
    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        raw = env.raw
        self.t += 1
        if self.phase == "plan":
            self._plan_grasp(raw, hand)
            self._go("above", hand)
        if self.phase == "above":
            tgt = np.array([*self.grasp[:2], self.z_above])
            if hand.pos()[2] < self.z_above - 0.03 and np.linalg.norm(tgt[:2] - hand.pos()[:2]) > 0.04:
                tgt[:2] = hand.pos()[:2]                 # rise first, then cross over
            a = hand.action(tgt, self.yaw_axis, -1.0)
            yaw_ok = abs(hand.closing_axis() @ self.yaw_axis) > 0.995
            if (np.linalg.norm(tgt - hand.pos()) < 0.015 and yaw_ok) or self.t > 80:
                self._go("descend", hand)
            return a, False
        if self.phase == "descend":
            a = hand.action(self.grasp, self.yaw_axis, -1.0, max_step=0.6)
            if np.linalg.norm(self.grasp - hand.pos()) < 0.006 or self._stalled(hand) or self.t > 50:
                self._go("close", hand)
            return a, False
        if self.phase == "close":
            a = hand.action(self.grasp, self.yaw_axis, 1.0, max_step=0.3)
            if self.t >= 12:
                held = hand.opening() > (0.002 if self.rim else 0.006)
                if held:
                    self.bottom0 = float(self._obj_points(raw)[:, 2].min())
                    self.hand_z0 = float(hand.pos()[2])
                    self.drop = float(hand.pos()[2] - self.bottom0)
                    self._go("lift", hand)
                else:
                    self.tries += 1
                    self._go("retry" if self.tries < 3 else "failed", hand)
            return a, False
        if self.phase in ("retry", "failed"):
            tgt = hand.pos() * [1, 1, 0] + [0, 0, self.grasp[2] + 0.12]
            a = hand.action(tgt, self.yaw_axis, -1.0)
            if self.t > 15 and self.phase == "retry":
                self._go("plan", hand)
            return a, self.phase == "failed" and self.t > 15
        xy, surface, top = self._target(raw)
        obj_pts = self._obj_points(raw)
        obj_xy = np.array(raw.sim.data.xpos[_body_id(raw, self.obj)][:2])
        carry_z = max(top, surface) + self.drop + 0.05
        steer = hand.pos()[:2] + (xy - obj_xy)       # steer the carried object, not the hand
        if self.phase == "lift":
            tgt = np.array([*hand.pos()[:2], max(carry_z, self.grasp[2] + 0.1)])
            a = hand.action(tgt, self.yaw_axis, 1.0)
            if hand.pos()[2] > tgt[2] - 0.02 or self.t > 60:
                # A nearly closed gripper on a thin rim can be holding nothing: check the object rose.
                hand_rise = hand.pos()[2] - self.hand_z0
                if hand_rise > 0.02 and obj_pts[:, 2].min() - self.bottom0 < 0.5 * hand_rise - 0.005:
                    self.tries += 1
                    self._go("retry" if self.tries < 3 else "failed", hand)
                else:
                    self._go("carry", hand)
            return a, False
        if self.phase == "carry":
            tgt = np.array([*steer, max(carry_z, self.grasp[2] + 0.1)])
            a = hand.action(tgt, self.yaw_axis, 1.0)
            if np.linalg.norm(xy - obj_xy) < 0.01 or self.t > 120:
                self._go("lower", hand)
            return a, False
        if self.phase == "lower":
            gap = obj_pts[:, 2].min() - surface
            tgt = np.array([*steer, hand.pos()[2] - gap + 0.012])
            a = hand.action(tgt, self.yaw_axis, 1.0, max_step=0.5)
            if gap < 0.018 or self._stalled(hand) or self.t > 80:
                self._go("release", hand)
            return a, False
        if self.phase == "release":
            a = hand.action(hand.pos(), self.yaw_axis, -1.0, max_step=0.2)
            if self.t >= 10:
                self._go("retreat", hand)
            return a, False
        # retreat: lift the open hand clear so it does not drag the object off the target
        tgt = hand.pos() * [1, 1, 0] + [0, 0, top + 0.12]
        return hand.action(tgt, self.yaw_axis, -1.0), self.t > 15
