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
