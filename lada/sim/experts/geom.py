"""Privileged geometry for the scripted experts: collision-box corners, grasp candidates, gripper frame.

All positions are world-frame metres. Collision geometry is what the fingers touch, so grasps are
planned on collision boxes (LIBERO objects are built from boxes), never on the visual meshes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FINGER_OPENING = 0.076      # Panda: widest graspable extent across the closing axis (m)
HAND_HALF_LENGTH = 0.105    # the hand is ~21 cm along its closing axis


def subtree_bodies(model: Any, root: int) -> np.ndarray:
    """Body ids of ``root`` and all its descendants (B,)."""
    parent = np.asarray(model.body_parentid)
    inside = np.zeros(model.nbody, dtype=bool)
    inside[root] = True
    for b in range(root + 1, model.nbody):          # MuJoCo orders bodies parent-before-child
        inside[b] = inside[parent[b]]
    return np.flatnonzero(inside)


def collision_geoms(model: Any, bodies: np.ndarray) -> np.ndarray:
    """Collision geom ids (G,) attached to ``bodies``."""
    gb = np.asarray(model.geom_bodyid)
    col = (np.asarray(model.geom_contype) != 0) | (np.asarray(model.geom_conaffinity) != 0)
    return np.flatnonzero(np.isin(gb, bodies) & col)


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def geom_corners(model: Any, data: Any, geoms: np.ndarray) -> np.ndarray:
    """World-frame corners of each geom's local bounding box -> (G*8, 3)."""
    if len(geoms) == 0:
        return np.zeros((0, 3))
    aabb = np.asarray(model.geom_aabb)[geoms]                   # (G, 6): centre (3), half size (3)
    local = aabb[:, None, :3] + _SIGNS[None] * aabb[:, None, 3:]   # (G, 8, 3)
    mats = np.asarray(data.geom_xmat)[geoms].reshape(-1, 3, 3)  # (G, 3, 3)
    world = np.einsum("gij,gkj->gki", mats, local) + np.asarray(data.geom_xpos)[geoms][:, None]
    return world.reshape(-1, 3)


def body_points(model: Any, data: Any, body: int) -> np.ndarray:
    """Collision-box corners of a body and its subtree (N, 3)."""
    return geom_corners(model, data, collision_geoms(model, subtree_bodies(model, body)))


def body_boxes(model: Any, data: Any, body: int) -> tuple[np.ndarray, np.ndarray]:
    """Collision geoms (G,) of a body's subtree and their world corners (G, 8, 3)."""
    geoms = collision_geoms(model, subtree_bodies(model, body))
    return geoms, geom_corners(model, data, geoms).reshape(len(geoms), 8, 3)


def find_handle(boxes: np.ndarray) -> tuple[np.ndarray, bool]:
    """The handle of an object given as collision boxes (G, 8, 3) -> (handle mask (G,), open top).

    The body's axis is the centre of its lowest boxes (the base); a handle is the boxes whose
    centres stand out from the axis by more than the body's typical radius + 1.5 cm, on the side
    of the farthest one (a moka pot's spout, on the other side, is not its handle). ``open top``
    is True when nothing covers the axis at the top (a mug, a bowl: grasp the rim), False for a
    lidded body (a moka pot: no rim to pinch).
    """
    centres = boxes.mean(axis=1)                                          # (G, 3)
    bottom, top = boxes[..., 2].min(), boxes[..., 2].max()
    base = boxes[..., 2].min(axis=1) < bottom + 0.005
    axis = centres[base, :2].mean(axis=0)
    rel = centres[:, :2] - axis
    dist = np.linalg.norm(rel, axis=1)
    far = int(np.argmax(dist))
    dirn = rel[far] / max(float(dist[far]), 1e-9)
    handle = (dist > np.median(dist) + 0.015) & (rel @ dirn > 0.7 * dist)
    top_boxes = boxes[..., 2].max(axis=1) > top - 0.02
    covered = top_boxes & (dist < 0.5 * np.median(dist[~handle])) if (~handle).any() else top_boxes
    return handle, not bool(covered.any())


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point (N, D) from the segment a-b (D,) -> (N,)."""
    ab = np.asarray(b, dtype=np.float64) - a
    t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_of(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> axis-angle vector (3,)."""
    cos = np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-8:
        return np.zeros(3)
    v = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if np.pi - angle < 1e-4:                                    # near pi: axis from the symmetric part
        w = np.sqrt(np.maximum((np.diag(rot) + 1) / 2, 0))
        i = int(np.argmax(w))
        axis = rot[:, i] + np.eye(3)[i]
        return axis / np.linalg.norm(axis) * angle
    return v / (2 * np.sin(angle)) * angle


def frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Orthonormal frame (3, 3) with columns [x', z x x', z] built from a closing axis x and approach z."""
    z = z / np.linalg.norm(z)
    x = x - z * (x @ z)
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def grasp_candidates(pts: np.ndarray, others: np.ndarray, grasp_z: float,
                     n_angles: int = 24) -> list[tuple[float, float, np.ndarray, float]]:
    """Score top-down grasps of an object whose collision corners are ``pts`` (N, 3).

    For each closing-axis yaw, the object's width across the fingers and the clearance of the
    fingers and of the 21 cm hand against neighbouring objects' corners ``others`` (M, 3) are
    measured. Returns [(score, yaw, centre (3,), width)], best (lowest score) first.
    """
    out = []
    band = pts[(pts[:, 2] > grasp_z - 0.03) & (pts[:, 2] < grasp_z + 0.03)]
    band = band if len(band) >= 4 else pts
    for yaw in np.linspace(0, np.pi, n_angles, endpoint=False):
        u = np.array([np.cos(yaw), np.sin(yaw)])
        v = np.array([-u[1], u[0]])
        pu, pv = band[:, :2] @ u, band[:, :2] @ v
        width = pu.max() - pu.min()
        centre_uv = np.array([(pu.max() + pu.min()) / 2, (pv.max() + pv.min()) / 2])
        centre = np.array([*(centre_uv[0] * u + centre_uv[1] * v), grasp_z])
        score = width / FINGER_OPENING
        if width > FINGER_OPENING - 0.004:
            score += 10.0
        if len(others):
            rel = others[:, :2] - centre[:2]
            ou, ov = np.abs(rel @ u), np.abs(rel @ v)
            above = others[:, 2] > grasp_z - 0.02
            # fingers: just outside the object along u, about a finger width along v
            fingers = above & (ou > width / 2) & (ou < width / 2 + 0.035) & (ov < 0.02)
            # hand/palm: the full hand length, some 6 cm above the fingertips
            hand = (others[:, 2] > grasp_z + 0.05) & (ou < HAND_HALF_LENGTH) & (ov < 0.035)
            score += 2.0 * fingers.sum() + 1.0 * hand.sum()
        out.append((float(score), float(yaw), centre, float(width)))
    out.sort(key=lambda c: c[0])
    return out


def xy_boxes(corners: np.ndarray, z_lo: float, z_hi: float) -> np.ndarray:
    """Axis-aligned xy boxes (B, 4) ``[xmin, ymin, xmax, ymax]`` of the geoms whose corners
    ``corners`` (B, 8, 3) reach into the height band ``[z_lo, z_hi]`` (what a sliding object hits)."""
    if len(corners) == 0:
        return np.zeros((0, 4))
    zmin, zmax = corners[..., 2].min(1), corners[..., 2].max(1)
    keep = (zmin < z_hi) & (zmax > z_lo)
    c = corners[keep]
    return np.concatenate([c[..., :2].min(1), c[..., :2].max(1)], axis=1)


def box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance from each xy point (..., 2) to each xy box (B, 4) ``[xmin, ymin, xmax, ymax]``,
    zero inside -> (..., B)."""
    p = points[..., None, :]
    gap = np.maximum(np.maximum(boxes[:, :2] - p, p - boxes[:, 2:]), 0.0)
    return np.linalg.norm(gap, axis=-1)


def _penetration(paths: np.ndarray, boxes: np.ndarray, radius: float) -> np.ndarray:
    """How deep a disc of ``radius`` swept along each sampled path (P, S, 2) enters the boxes
    (B, 4): sum over samples and boxes of max(0, radius - distance) -> (P,)."""
    if len(boxes) == 0:
        return np.zeros(len(paths))
    dist = box_distance(paths, boxes)                                 # (P, S, B)
    return np.maximum(radius - dist, 0.0).sum(axis=(1, 2))


def push_path(start: np.ndarray, goal: np.ndarray, radius: float, boxes: np.ndarray,
              reach: tuple[np.ndarray, float] | None = None, goal_slack: float = 0.025,
              span: float = 0.2, grid: float = 0.02, ds: float = 0.01,
              weight: float = 200.0) -> list[np.ndarray]:
    """Waypoints (each (2,), the last the goal) for sliding a disc of ``radius`` from ``start`` to
    within ``goal_slack`` of ``goal`` past the obstacle ``boxes`` (B, 4), staying inside the
    ``reach`` disc (centre (2,), radius) where one is given.

    Candidates are the straight segment and every two-segment detour through a grid of waypoints
    around the midpoint, to each of 9 goal points in the slack square. The cost is the path
    length, plus the goal point's distance from ``goal``, plus ``weight`` x the disc's penetration
    into the boxes and its excursion out of reach, integrated along the path: a soft cost, so a
    box the disc already touches at the start does not rule every path out.
    """
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    offs = np.array([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)]) * goal_slack
    goals = goal + offs                                               # (9, 2)
    ticks = np.arange(-span, span + 1e-9, grid)
    vias = (start + goal) / 2 + np.stack(np.meshgrid(ticks, ticks), -1).reshape(-1, 2)   # (V, 2)
    n = int(np.ceil((2 * span + np.linalg.norm(goal - start)) / ds))
    s = np.linspace(0.0, 1.0, n)[None, :, None]                       # (1, S, 1)

    def excess(path: np.ndarray) -> np.ndarray:                       # (P, S, 2) -> (P,)
        pen = _penetration(path, boxes, radius)
        if reach is not None:
            pen = pen + np.maximum(np.linalg.norm(path - reach[0], axis=-1) - reach[1], 0.0).sum(1)
        return pen

    best: tuple[float, list[np.ndarray]] | None = None
    for g in goals:
        l1, l2 = np.linalg.norm(vias - start, axis=1), np.linalg.norm(g - vias, axis=1)
        # Each sample stands for 1/S of its leg's length.
        pen = (excess(start + s * (vias[:, None] - start)) * l1
               + excess(vias[:, None] + s * (g - vias[:, None])) * l2) / n
        cost = l1 + l2 + np.linalg.norm(g - goal) + weight * pen      # slack only where it pays
        straight_pen = float(excess((start + s[0] * (g - start))[None])[0]) * np.linalg.norm(g - start) / n
        straight = float(np.linalg.norm(g - start) + np.linalg.norm(g - goal) + weight * straight_pen)
        k = int(np.argmin(cost))
        cand = (straight, [g]) if straight <= cost[k] + 1e-3 else (float(cost[k]), [vias[k], g])
        if best is None or cand[0] < best[0]:
            best = cand
    assert best is not None
    return best[1]


def hand_clearance(centres: np.ndarray, yaws: np.ndarray, boxes: np.ndarray,
                   half_length: float = HAND_HALF_LENGTH, half_width: float = 0.038) -> np.ndarray:
    """Clearance (m) between the Panda hand's footprint and obstacle ``boxes`` (B, 4) for each
    closing-axis yaw (Y,), the worst over the hand positions ``centres`` (N, 2) -> (Y,).

    The footprint is the hand's collision box seen from above: ``half_length`` along the closing
    axis, ``half_width`` across it; negative clearance is overlap.
    """
    if len(boxes) == 0:
        return np.full(len(yaws), np.inf)
    u = np.stack([np.cos(yaws), np.sin(yaws)], -1)                       # (Y, 2)
    t = np.linspace(-half_length, half_length, 15)
    pts = centres[None, :, None, :] + t[None, None, :, None] * u[:, None, None, :]   # (Y, N, 15, 2)
    return box_distance(pts, boxes).min(axis=(1, 2, 3)) - half_width
