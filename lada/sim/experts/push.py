"""Sliding a flat object across the table (``On`` a table region) for the scripted LIBERO experts.

A plate is wider than the open fingers and too thin to grasp by its rim reliably (4/50 on
libero_goal task 5 as a rim pick), so the closed fingertips go down inside it and drag it by its
inner rim, along a path planned around the objects on the table (a straight push shoves it into
the cream cheese in most init states).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.experts.articulated import geom_boxes
from lada.sim.experts.geom import FINGER_OPENING, body_points, box_distance, hand_clearance, push_path, xy_boxes
from lada.sim.experts.hand import Hand
from lada.sim.experts.skill import Phased

REACH = 0.8           # m, grip site from the robot base in xy, low over the table (the arm stalls past it)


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


class Push(Phased):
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
        corners = [geom_boxes(raw, int(raw.obj_body_id[n]))[1] for n in others]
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
