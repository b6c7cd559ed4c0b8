"""Per-dataset standardisation of Open X-Embodiment (and our own) RLDS datasets.

An :class:`OxeEntry` says where a dataset keeps its image, language and action, and how its raw
action maps to the canonical ``[dx,dy,dz, rx,ry,rz, g]`` (metres and radians per control step,
gripper 1 = close). The built-in entries live in ``oxe_registry.yaml`` beside this module; a user
dataset is described by a YAML file with the same fields (``load_entry("my.yaml")``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from lada.actions import osc_to_canonical

REGISTRY_PATH = Path(__file__).with_name("oxe_registry.yaml")
ROT_ENCODINGS = ("rpy", "axis_angle", "quat_xyzw", "none")
GRIPPER_CONVENTIONS = ("close_positive", "open_positive", "relative", "constant_open",
                       "constant_closed")


class EntryError(ValueError):
    """An episode or schema that does not fit its registry entry (names the key)."""

    def __init__(self, key: str, reason: str) -> None:
        self.key, self.reason = key, reason
        super().__init__(f"key {key!r}: {reason}")


@dataclass(frozen=True)
class OxeEntry:
    """One dataset's keys and action convention (fields documented in oxe_registry.yaml)."""

    name: str
    image_key: str
    language_key: str
    action_keys: tuple[str, ...]
    action_dim: int
    translation: dict = field(default_factory=dict)
    rotation: dict = field(default_factory=dict)
    gripper: dict = field(default_factory=dict)
    weight: float = 1.0
    included: bool = True
    exclude_reason: str = ""
    source: str = ""
    wrist_key: str | None = None
    state_key: str | None = None
    convert: str = "generic"
    drop_first_step: bool = False

    def __post_init__(self) -> None:
        where = f"registry entry {self.name!r}"
        if self.weight < 0:
            raise ValueError(f"{where}: weight must be >= 0, got {self.weight}")
        if not self.action_keys or self.action_dim <= 0:
            raise ValueError(f"{where}: needs action_keys and a positive action_dim")
        if self.convert not in ("generic", "osc_pose"):
            raise ValueError(f"{where}: convert must be 'generic' or 'osc_pose', got {self.convert!r}")
        if self.convert == "osc_pose" and self.action_dim != 7:
            raise ValueError(f"{where}: convert=osc_pose needs action_dim 7")
        if not self.included and not self.exclude_reason:
            raise ValueError(f"{where}: an excluded entry must say why (exclude_reason)")
        enc = self.rotation.get("encoding", "none")
        if enc not in ROT_ENCODINGS:
            raise ValueError(f"{where}: rotation.encoding must be one of {ROT_ENCODINGS}, got {enc!r}")
        want = {"quat_xyzw": 4, "none": 0}.get(enc, 3)
        if len(self.rotation.get("index", [])) != want:
            raise ValueError(f"{where}: rotation.index must have {want} entries for encoding {enc}")
        if not 1 <= len(self.translation.get("index", [])) <= 3:
            raise ValueError(f"{where}: translation.index must list 1 to 3 action indices")
        conv = self.gripper.get("convention")
        if conv not in GRIPPER_CONVENTIONS:
            raise ValueError(f"{where}: gripper.convention must be one of {GRIPPER_CONVENTIONS}, got {conv!r}")
        if conv not in ("constant_open", "constant_closed") and "index" not in self.gripper:
            raise ValueError(f"{where}: gripper.index is required for convention {conv}")
        if self.included and self.convert == "generic":
            for part in ("translation", "rotation"):
                spec = getattr(self, part)
                if spec.get("encoding", "") != "none" and spec.get("scale") is None:
                    raise ValueError(f"{where}: included but {part}.scale is unknown (null); "
                                     f"set it or mark the entry excluded")
        indices = list(self.translation["index"]) + list(self.rotation.get("index", []))
        if "key" not in self.gripper and "index" in self.gripper:
            indices.append(self.gripper["index"])
        if indices and max(indices) >= self.action_dim:
            raise ValueError(f"{where}: action index {max(indices)} >= action_dim {self.action_dim}")

    @classmethod
    def from_dict(cls, name: str, d: dict) -> "OxeEntry":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"registry entry {name!r}: unknown fields {sorted(unknown)}")
        d = {**d, "name": d.get("name", name), "action_keys": tuple(d.get("action_keys", ()))}
        return cls(**d)

    def required_keys(self) -> list[str]:
        keys = [self.image_key, self.language_key, *self.action_keys]
        if "key" in self.gripper:
            keys.append(self.gripper["key"])
        return keys


@lru_cache(maxsize=1)
def registry() -> dict[str, OxeEntry]:
    """Every built-in entry by name."""
    import yaml

    raw = yaml.safe_load(REGISTRY_PATH.read_text())
    return {name: OxeEntry.from_dict(name, dict(d)) for name, d in raw.items()}


def get_entry(name: str) -> OxeEntry:
    reg = registry()
    if name not in reg:
        raise KeyError(f"no registry entry {name!r}; known: {', '.join(sorted(reg))}")
    return reg[name]


def load_entry(path: str | Path) -> OxeEntry:
    """A user entry from YAML: the fields of a registry entry at top level (``name`` optional)."""
    import yaml

    path = Path(path)
    d = yaml.safe_load(path.read_text())
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping of entry fields")
    try:
        return OxeEntry.from_dict(d.get("name", path.stem), d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from e


def magic_soup() -> dict[str, float]:
    """OpenVLA oxe_magic_soup weights of the OXE entries included by default."""
    return {n: e.weight for n, e in registry().items()
            if e.included and not n.startswith(("libero", "mimicgen", "rlds_template"))}


# ----------------------------------------------------------------------------- conversion
def raw_action(features: dict[str, Any], entry: OxeEntry, num_steps: int) -> np.ndarray:
    """Concatenate the entry's action keys -> (T, D) float32; EntryError names a bad key."""
    parts = []
    for key in entry.action_keys:
        if key not in features:
            raise EntryError(key, "missing")
        v = np.asarray(features[key], dtype=np.float32)
        if v.shape[:1] != (num_steps,):
            raise EntryError(key, f"has shape {v.shape}, expected {num_steps} steps")
        parts.append(v.reshape(num_steps, -1))
    raw = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    if raw.shape[1] != entry.action_dim:
        raise EntryError(entry.action_keys[0],
                         f"action has {raw.shape[1]} values per step, entry expects {entry.action_dim}")
    return raw


def to_canonical(raw: np.ndarray, entry: OxeEntry, gripper_source: np.ndarray | None = None
                 ) -> np.ndarray:
    """(T, D) raw actions -> (T, 7) canonical float32 [dx,dy,dz, rx,ry,rz, g]."""
    if entry.convert == "osc_pose":
        return osc_to_canonical(raw)
    T = raw.shape[0]
    out = np.zeros((T, 7), dtype=np.float32)
    tr = entry.translation
    idx = list(tr["index"])
    sign = np.asarray(tr.get("sign", [1.0] * len(idx)), dtype=np.float32)
    out[:, : len(idx)] = raw[:, idx] * sign * float(tr["scale"])
    rot = entry.rotation
    enc = rot.get("encoding", "none")
    if enc != "none":
        r = raw[:, list(rot["index"])]
        if enc == "quat_xyzw":
            r = quat_to_rotvec(r)
        # rpy deltas are per-step small angles: the first-order rotation vector equals them.
        sign = np.asarray(rot.get("sign", [1.0, 1.0, 1.0]), dtype=np.float32)
        out[:, 3:6] = r * sign * float(rot.get("scale", 1.0))
    out[:, 6] = gripper_closed(raw, entry, gripper_source)
    return out


def gripper_closed(raw: np.ndarray, entry: OxeEntry, source: np.ndarray | None = None) -> np.ndarray:
    """(T,) float32 canonical gripper (1 = close) from the entry's convention."""
    g = entry.gripper
    conv, thr = g["convention"], float(g.get("threshold", 0.0))
    T = raw.shape[0]
    if conv == "constant_open":
        return np.zeros(T, dtype=np.float32)
    if conv == "constant_closed":
        return np.ones(T, dtype=np.float32)
    col = (source if source is not None else raw)
    v = np.asarray(col, dtype=np.float32).reshape(T, -1)[:, int(g["index"])]
    if conv == "close_positive":
        return (v > thr).astype(np.float32)
    if conv == "open_positive":
        return (v <= thr).astype(np.float32)
    return relative_to_absolute(v, thr)


def relative_to_absolute(v: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(T,) relative gripper commands (+1 close, -1 open, 0 keep) -> (T,) absolute 1 = closed.

    Steps before the first command take the state opposite to it (a first "close" means the
    gripper was open); an episode without any command is open throughout."""
    cmd = np.where(v > threshold, 1, np.where(v < -threshold, -1, 0))
    nz = cmd != 0
    if not nz.any():
        return np.zeros(v.shape, dtype=np.float32)
    last = np.maximum.accumulate(np.where(nz, np.arange(len(v)), -1))
    first = int(np.argmax(nz))
    state = np.where(last >= 0, cmd[np.maximum(last, 0)], -cmd[first])
    return (state > 0).astype(np.float32)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions (x, y, z, w) -> (T, 3) rotation vectors (axis * angle, radians)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, 3:4] < 0, -q, q)             # the shorter of the two equivalent rotations
    v, w = q[:, :3], q[:, 3]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, w)
    scale = np.where(s > 1e-9, angle / np.maximum(s, 1e-12), 2.0)
    return (v * scale[:, None]).astype(np.float32)


def check_schema(features: dict, entry: OxeEntry, where: str) -> None:
    """Fail at once when a dataset's features.json lacks a key the entry needs (or its size is
    wrong). ``features`` is :func:`lada.data.rlds.parse_features` output."""
    for key in entry.required_keys():
        if key not in features:
            raise EntryError(key, f"not in {where}/features.json (entry {entry.name!r}); "
                                  f"dataset keys: {', '.join(sorted(features))}")
    dims = 0
    for key in entry.action_keys:
        shape = features[key].shape
        dims += int(np.prod(shape)) if shape else 1
    if all(-1 not in features[k].shape for k in entry.action_keys) and dims != entry.action_dim:
        raise EntryError(entry.action_keys[0], f"{where}/features.json declares {dims} action "
                                               f"values per step, entry {entry.name!r} expects {entry.action_dim}")
    if features[entry.image_key].kind != "image":
        raise EntryError(entry.image_key, f"is not an image feature in {where}/features.json")


# ----------------------------------------------------------------------------- statistics
class ActionStats:
    """Streaming per-dimension statistics of (N, D) actions in bounded memory.

    mean/std/min/max are exact (float64 sums); q01/q99 come from a log-binned histogram
    (relative error <= ``rel_err`` in magnitude; zeros and exact values such as the 0/1 gripper
    come out exact because results are clamped to the observed [min, max])."""

    def __init__(self, dim: int = 7, rel_err: float = 1e-3, lo: float = 1e-9, hi: float = 1e4) -> None:
        self.dim, self.lo = dim, lo
        self.log_gamma = float(np.log1p(2 * rel_err))
        self.kmin = int(np.floor(np.log(lo) / self.log_gamma))
        self.nbins = int(np.ceil(np.log(hi) / self.log_gamma)) - self.kmin + 1
        self.pos = np.zeros((dim, self.nbins), dtype=np.int64)
        self.neg = np.zeros((dim, self.nbins), dtype=np.int64)
        self.zero = np.zeros(dim, dtype=np.int64)
        self.n = 0
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, a: np.ndarray) -> None:
        """Add (N, D) finite actions."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, self.dim)
        if not len(a):
            return
        self.n += len(a)
        self.sum += a.sum(0)
        self.sumsq += (a * a).sum(0)
        self.min = np.minimum(self.min, a.min(0))
        self.max = np.maximum(self.max, a.max(0))
        mag = np.abs(a)
        small = mag < self.lo
        self.zero += small.sum(0)
        k = np.clip(np.floor(np.log(np.maximum(mag, self.lo)) / self.log_gamma).astype(np.int64)
                    - self.kmin, 0, self.nbins - 1)
        flat = k + np.arange(self.dim)[None, :] * self.nbins
        for sel, hist in ((~small & (a > 0), self.pos), (~small & (a < 0), self.neg)):
            hist += np.bincount(flat[sel], minlength=self.dim * self.nbins).reshape(self.dim, self.nbins)

    def quantile(self, q: float) -> np.ndarray:
        """(D,) approximate q-quantiles."""
        out = np.zeros(self.dim)
        if self.n == 0:
            return out
        rank = q * (self.n - 1)
        for d in range(self.dim):
            counts = np.concatenate([self.neg[d, ::-1], [self.zero[d]], self.pos[d]])
            i = int(np.searchsorted(np.cumsum(counts), rank, side="right"))
            i = min(i, len(counts) - 1)
            if i < self.nbins:
                val = -np.exp((self.nbins - 1 - i + self.kmin + 0.5) * self.log_gamma)
            elif i == self.nbins:
                val = 0.0
            else:
                val = np.exp((i - self.nbins - 1 + self.kmin + 0.5) * self.log_gamma)
            out[d] = np.clip(val, self.min[d], self.max[d])
        return out

    def result(self) -> dict[str, Any]:
        """{"count", "mean", "std", "min", "max", "q01", "q99"} as plain lists."""
        if self.n == 0:
            return {"count": 0}
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean ** 2, 0.0))
        r = lambda x: [float(np.float32(v)) for v in x]  # noqa: E731 - float32 precision is what is stored
        return {"count": int(self.n), "mean": r(mean), "std": r(std), "min": r(self.min),
                "max": r(self.max), "q01": r(self.quantile(0.01)), "q99": r(self.quantile(0.99))}
