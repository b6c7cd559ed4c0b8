"""Action units. Canonical LaDA actions are ``[dx,dy,dz, rx,ry,rz, g]`` in metres and radians per
control step with gripper 1 = close, 0 = open. robosuite's OSC_POSE (20 Hz) takes [-1, 1] per
dimension = ±0.05 m and ±0.5 rad per step, gripper -1 = open, +1 = close."""

from __future__ import annotations

import numpy as np

OSC_POS_SCALE = 0.05   # metres per step at |action| = 1
OSC_ROT_SCALE = 0.5    # radians per step at |action| = 1


def osc_to_canonical(a: np.ndarray) -> np.ndarray:
    """(..., 7) OSC_POSE env actions -> (..., 7) canonical actions (float32)."""
    a = np.asarray(a, dtype=np.float32)
    out = np.empty_like(a)
    out[..., :3] = a[..., :3] * OSC_POS_SCALE
    out[..., 3:6] = a[..., 3:6] * OSC_ROT_SCALE
    out[..., 6] = (a[..., 6] > 0).astype(np.float32)
    return out


def canonical_to_osc(a: np.ndarray) -> np.ndarray:
    """(..., 7) canonical -> (..., 7) OSC_POSE env actions, clipped to [-1, 1]; gripper binarised."""
    a = np.asarray(a, dtype=np.float32)
    out = np.empty_like(a)
    out[..., :3] = a[..., :3] / OSC_POS_SCALE
    out[..., 3:6] = a[..., 3:6] / OSC_ROT_SCALE
    out[..., 6] = np.where(a[..., 6] > 0.5, 1.0, -1.0)
    return np.clip(out, -1.0, 1.0)
