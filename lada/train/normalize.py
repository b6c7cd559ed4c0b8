"""Action normalisation of the fine-tuning targets, stored in the checkpoint with the weights.

``q01_q99`` (default, OpenVLA's): arm dimensions map [q01, q99] -> [-1, 1], clipped; ``mean_std``:
(a - mean) / std. The gripper (canonical 0 = open, 1 = close) always maps to 2g - 1, so the sign
of the prediction is the binarised command. Dimensions with (almost) no spread map to 0.
Statistics of several datasets are merged conservatively (widest quantiles, mean of means,
largest std).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
from lada.data.frames import compute_state_stats  # noqa: F401  (re-exported: the dataset computes it)

STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")
_EPS = 1e-8


def read_stats(frames_dir: str | Path) -> dict[str, list[float]]:
    """``<frames dir>/stats.json`` -> {mean, std, min, max, q01, q99: 7 floats each}."""
    path = Path(frames_dir) / "stats.json"
    if not path.is_file():
        raise FileNotFoundError(f"action statistics not found: {path}")
    d = json.loads(path.read_text())
    if "mean" not in d:
        # `lada ingest` writes {dataset name: stats}: one entry per dataset in the frames dir
        parts = [validate_stats(v, f"{path}[{name}]") for name, v in sorted(d.items()) if isinstance(v, Mapping)]
        if not parts:
            raise ValueError(f"{path}: no action statistics (expected mean/std/... or {{dataset: stats}})")
        return parts[0] if len(parts) == 1 else merge_stats(parts)
    return validate_stats(d, str(path))


def validate_stats(d: Mapping[str, Any], where: str = "action_stats") -> dict[str, list[float]]:
    out = {}
    for k in STAT_KEYS:
        v = np.asarray(d.get(k, []), dtype=np.float64)
        if v.shape != (7,) or not np.isfinite(v).all():
            raise ValueError(f"{where}: key {k!r} must be 7 finite numbers, got {d.get(k)!r}")
        out[k] = v.tolist()
    return out


def merge_stats(stats: Iterable[Mapping[str, list[float]]]) -> dict[str, list[float]]:
    s = [{k: np.asarray(v[k]) for k in STAT_KEYS} for v in stats]
    if not s:
        raise ValueError("no action statistics to merge")
    return {"mean": np.mean([x["mean"] for x in s], 0).tolist(), "std": np.max([x["std"] for x in s], 0).tolist(),
            "min": np.min([x["min"] for x in s], 0).tolist(), "max": np.max([x["max"] for x in s], 0).tolist(),
            "q01": np.min([x["q01"] for x in s], 0).tolist(), "q99": np.max([x["q99"] for x in s], 0).tolist()}


def compute_stats(actions: np.ndarray) -> dict[str, list[float]]:
    """(N, 7) canonical actions -> the stats dict (what the data stage writes to stats.json)."""
    a = np.asarray(actions, dtype=np.float64)
    a = a[np.isfinite(a).all(1)]
    if len(a) == 0:
        raise ValueError("cannot compute action statistics of zero finite actions")
    return {"mean": a.mean(0).tolist(), "std": a.std(0).tolist(), "min": a.min(0).tolist(),
            "max": a.max(0).tolist(), "q01": np.quantile(a, 0.01, 0).tolist(), "q99": np.quantile(a, 0.99, 0).tolist()}


class ActionNormalizer:
    """Canonical (..., 7) <-> normalised (..., 7), numpy or torch."""

    def __init__(self, stats: Mapping[str, list[float]], method: str = "q01_q99") -> None:
        self.stats, self.method = validate_stats(stats), method
        if method == "q01_q99":
            lo, hi = np.asarray(self.stats["q01"]), np.asarray(self.stats["q99"])
            self.center, self.scale = (hi + lo) / 2, (hi - lo) / 2
        elif method == "mean_std":
            self.center, self.scale = np.asarray(self.stats["mean"]), np.asarray(self.stats["std"])
        else:
            raise ValueError(f"unknown normalization {method!r}")
        self.valid = self.scale > _EPS
        self.center[6], self.scale[6], self.valid[6] = 0.5, 0.5, True       # gripper: 2g - 1
        self.scale = np.where(self.valid, self.scale, 1.0)

    def _consts(self, like: Any) -> tuple[Any, Any, Any]:
        if isinstance(like, torch.Tensor):
            f = lambda x: torch.as_tensor(x, dtype=like.dtype if like.is_floating_point() else torch.float32,
                                          device=like.device)
            return f(self.center), f(self.scale), torch.as_tensor(self.valid, device=like.device)
        return self.center.astype(np.float32), self.scale.astype(np.float32), self.valid

    def normalize(self, a: Any) -> Any:
        c, s, v = self._consts(a)
        y = (a - c) / s
        if isinstance(a, torch.Tensor):
            y = torch.where(v, y, torch.zeros_like(y))
            return y.clamp(-1, 1) if self.method == "q01_q99" else y
        y = np.where(v, y, 0.0).astype(np.float32)
        return np.clip(y, -1, 1) if self.method == "q01_q99" else y

    def unnormalize(self, y: Any) -> Any:
        c, s, v = self._consts(y)
        a = y * s + c
        if isinstance(y, torch.Tensor):
            return torch.where(v, a, c.expand_as(a))
        return np.where(v, a, c).astype(np.float32)

    def state(self) -> dict[str, Any]:
        return {"stats": self.stats, "method": self.method}


class StateNormalizer:
    """Robot state (..., D) -> (s - mean) / std, mean and std of the training split (``state_stats``
    of the checkpoint), so the state's components reach ``state_proj`` at O(1) whatever their units
    (metres, radians, finger qpos of a few cm). A dimension with (almost) no spread maps to 0, as
    the action targets' do."""

    def __init__(self, stats: Mapping[str, Any]) -> None:
        mean = np.asarray(stats.get("mean", []), dtype=np.float64)
        std = np.asarray(stats.get("std", []), dtype=np.float64)
        if mean.ndim != 1 or mean.shape != std.shape or len(mean) == 0 \
                or not (np.isfinite(mean).all() and np.isfinite(std).all()):
            raise ValueError(f"state_stats must hold 'mean' and 'std' of equal length D > 0, finite, got {dict(stats)!r}")
        self.stats = {"mean": mean.tolist(), "std": std.tolist()}
        self.dim = len(mean)
        self.mean, self.valid = mean, std > _EPS
        self.scale = np.where(self.valid, std, 1.0)

    def normalize(self, s: Any) -> Any:
        """(..., D) numpy or torch -> (..., D) float32 (torch: the input's float dtype and device)."""
        if s.shape[-1] != self.dim:
            raise ValueError(f"state must have {self.dim} entries (state_stats), got shape {tuple(s.shape)}")
        if isinstance(s, torch.Tensor):
            dt = s.dtype if s.is_floating_point() else torch.float32
            f = lambda x: torch.as_tensor(x, dtype=dt, device=s.device)
            y = (s.to(dt) - f(self.mean)) / f(self.scale)
            return torch.where(torch.as_tensor(self.valid, device=s.device), y, torch.zeros_like(y))
        y = (np.asarray(s, dtype=np.float32) - self.mean.astype(np.float32)) / self.scale.astype(np.float32)
        return np.where(self.valid, y, 0.0).astype(np.float32)
