"""Π: the language-grounded decomposition of a 7-DoF action into three primitives (paper §3.2).

An action ``[dx,dy,dz, rx,ry,rz, g]`` (canonical: metres and radians per control step, gripper
1 = close) becomes three integer ids:

* translation: "no translation" below a dead zone, else direction × distance bin,
  phrased "move [dist] meters along [dir]";
* rotation: "no rotation" below a dead zone, else axis × magnitude bin in degrees,
  phrased "rotate [mag] degrees around [axis]";
* gripper: "open the gripper" / "close the gripper".

Directions come from a *scheme*: ``axes6`` (the six signed axes; the dominant component wins) or
``grid26`` (the 26 non-zero sign patterns of a 3×3×3 grid; a component counts when it is at least
``grid_ratio`` of the largest). The distance is the projection of the vector on the chosen unit
direction, so ``compose`` (representative distance × unit direction) lands within half a bin of
the action along that direction, and ``decompose(compose(decompose(a))) == decompose(a)``.

Id layout per primitive: 0 = "none", then ``1 + direction * n_bins + bin``. Everything is
vectorised over rows; nothing loops in Python over actions.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import numpy as np

SCHEMES = ("axes6", "grid26")
_AXES = "xyz"


def _directions(scheme: str) -> tuple[np.ndarray, list[str]]:
    """Unit direction vectors (D, 3) and their names ("+x", "+x-y", ...)."""
    if scheme == "axes6":
        pats = [tuple(s if k == a else 0 for k in range(3)) for a in range(3) for s in (1, -1)]
    elif scheme == "grid26":
        pats = [p for p in itertools.product((1, 0, -1), repeat=3) if any(p)]
    else:
        raise ValueError(f"unknown direction scheme {scheme!r}; expected one of {SCHEMES}")
    p = np.asarray(pats, dtype=np.float64)
    names = ["".join(("+" if s > 0 else "-") + _AXES[k] for k, s in enumerate(pat) if s) for pat in pats]
    return p / np.linalg.norm(p, axis=1, keepdims=True), names


def _fmt(x: float) -> str:
    return f"{x:.4g}"


@dataclass(frozen=True)
class PrimitiveSpec:
    """Bins of Π. ``*_edges`` are the ascending upper edges of the magnitude bins; the first bin
    starts at the dead zone and magnitudes past the last edge fall in the last bin."""

    translation_scheme: str = "axes6"
    translation_deadzone: float = 0.001                       # metres per step
    translation_edges: tuple[float, ...] = (0.003, 0.007, 0.013, 0.027, 0.05)
    rotation_scheme: str = "axes6"
    rotation_deadzone: float = 1.0                            # degrees per step
    rotation_edges: tuple[float, ...] = (3.0, 7.0, 12.0, 20.0, 30.0)
    grid_ratio: float = 0.5                                   # grid26: component counts if >= ratio * max
    gripper_threshold: float = 0.5                            # g > threshold = close

    # derived, not part of the config
    _tdirs: np.ndarray = field(init=False, repr=False, compare=False)
    _tnames: list[str] = field(init=False, repr=False, compare=False)
    _rdirs: np.ndarray = field(init=False, repr=False, compare=False)
    _rnames: list[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("translation", "rotation"):
            dz = getattr(self, f"{name}_deadzone")
            edges = tuple(float(e) for e in getattr(self, f"{name}_edges"))
            object.__setattr__(self, f"{name}_edges", edges)
            if dz < 0 or not edges or edges[0] <= dz or any(b <= a for a, b in zip(edges, edges[1:])):
                raise ValueError(f"{name}: need 0 <= deadzone < edges[0] < edges[1] < ...; got {dz}, {edges}")
        if not 0 < self.grid_ratio <= 1:
            raise ValueError(f"grid_ratio must be in (0, 1], got {self.grid_ratio}")
        td, tn = _directions(self.translation_scheme)
        rd, rn = _directions(self.rotation_scheme)
        object.__setattr__(self, "_tdirs", td)
        object.__setattr__(self, "_tnames", tn)
        object.__setattr__(self, "_rdirs", rd)
        object.__setattr__(self, "_rnames", rn)

    @classmethod
    def from_params(cls, d: dict[str, Any] | None) -> "PrimitiveSpec":
        d = dict(d or {})
        known = {f for f in cls.__dataclass_fields__ if not f.startswith("_")}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown primitives params {sorted(unknown)}; known: {sorted(known)}")
        for k in ("translation_edges", "rotation_edges"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        d["translation_edges"] = list(self.translation_edges)
        d["rotation_edges"] = list(self.rotation_edges)
        return d

    # ---- vocabularies -------------------------------------------------------------------------
    @staticmethod
    def _mids(dz: float, edges: tuple[float, ...]) -> np.ndarray:
        lo = np.asarray((dz,) + edges[:-1])
        return (lo + np.asarray(edges)) / 2

    @property
    def translation_values(self) -> np.ndarray:
        """(n_bins,) representative distance of each bin, metres."""
        return self._mids(self.translation_deadzone, self.translation_edges)

    @property
    def rotation_values(self) -> np.ndarray:
        """(n_bins,) representative magnitude of each bin, degrees."""
        return self._mids(self.rotation_deadzone, self.rotation_edges)

    @property
    def n_translation(self) -> int:
        return 1 + len(self._tnames) * len(self.translation_edges)

    @property
    def n_rotation(self) -> int:
        return 1 + len(self._rnames) * len(self.rotation_edges)

    @property
    def n_gripper(self) -> int:
        return 2

    def sizes(self) -> dict[str, int]:
        return {"translation": self.n_translation, "rotation": self.n_rotation, "gripper": self.n_gripper}

    def vocab(self, name: str) -> list[str]:
        """The phrase of every id of one primitive, in id order."""
        if name == "translation":
            return ["no translation"] + [f"move {_fmt(v)} meters along {d}"
                                         for d in self._tnames for v in self.translation_values]
        if name == "rotation":
            return ["no rotation"] + [f"rotate {_fmt(v)} degrees around {d}"
                                      for d in self._rnames for v in self.rotation_values]
        if name == "gripper":
            return ["open the gripper", "close the gripper"]
        raise KeyError(f"unknown primitive {name!r}; expected translation, rotation or gripper")


class Primitives(NamedTuple):
    translation: np.ndarray   # (N,) int16 ids
    rotation: np.ndarray      # (N,) int16 ids
    gripper: np.ndarray       # (N,) int16 ids


def validate_actions(actions: np.ndarray) -> np.ndarray:
    """(N, 7) finite float32/float64 (no copy when it already is), or a ValueError naming the
    first bad row."""
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"actions must have shape (N, 7), got {a.shape}")
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float64)
    # a row sum is non-finite iff a value is (or, rarely, finite values overflow): check the
    # (N,) sums first and look at the (N, 7) values only when something is flagged
    rowsum = a.sum(axis=1)
    if not np.isfinite(rowsum).all():
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"non-finite action at row {i}: {a[i].tolist()} ({int(bad.sum())} bad rows)")
    return a


def _axes6(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns (N,) ×3 -> (direction index (N,) = 2·axis + [negative], distance (N,)).
    Ties go to the first axis, like argmax. Works column-wise: no (N, 3) temporaries."""
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    m = np.maximum(np.maximum(ax, ay), az)
    is_x, is_y = ax >= m, ay >= m
    axis = np.where(is_x, 0, np.where(is_y, 1, 2))
    comp = np.where(is_x, x, np.where(is_y, y, z))
    return axis * 2 + (comp < 0), m


def _grid(v: np.ndarray, dirs: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) -> (index into the 26 sign-pattern directions (N,), projection on it (N,))."""
    mag = np.abs(v)
    keep = mag >= ratio * mag.max(axis=1, keepdims=True)
    pattern = np.where(keep, np.sign(v), 0.0)
    d = (pattern @ dirs.T).argmax(axis=1)     # a pattern's own unit direction scores highest
    return d, np.einsum("nk,nk->n", v, dirs[d])


def _encode(a: np.ndarray, cols: slice, dirs: np.ndarray, scheme: str, ratio: float, dz: float,
            edges: tuple[float, ...]) -> np.ndarray:
    """Columns ``cols`` of (N, 7) -> (N,) int16 ids; 0 inside the dead zone, bins left-closed."""
    if scheme == "axes6":
        d, dist = _axes6(a[:, cols.start], a[:, cols.start + 1], a[:, cols.start + 2])
    else:
        d, dist = _grid(a[:, cols], dirs, ratio)
    b = np.minimum(np.searchsorted(np.asarray(edges, dtype=a.dtype), dist, side="right"), len(edges) - 1)
    return np.where(dist < dz, 0, 1 + d * len(edges) + b).astype(np.int16)


def decompose(actions: np.ndarray, spec: PrimitiveSpec | None = None) -> Primitives:
    """(N, 7) canonical actions -> Primitives of (N,) int16 ids."""
    spec = spec or PrimitiveSpec()
    a = validate_actions(actions)
    t = _encode(a, slice(0, 3), spec._tdirs, spec.translation_scheme, spec.grid_ratio,
                spec.translation_deadzone, spec.translation_edges)
    # compare radians against edges converted once, instead of converting every action
    r = _encode(a, slice(3, 6), spec._rdirs, spec.rotation_scheme, spec.grid_ratio,
                float(np.radians(spec.rotation_deadzone)), tuple(np.radians(spec.rotation_edges)))
    g = (a[:, 6] > spec.gripper_threshold).astype(np.int16)
    return Primitives(t, r, g)


def describe(p: Primitives, spec: PrimitiveSpec | None = None) -> list[str]:
    """The language form of each row: "move 0.02 meters along +x, rotate 5 degrees around +z, close the gripper"."""
    spec = spec or PrimitiveSpec()
    parts = [np.asarray(spec.vocab(n), dtype=object)[np.asarray(ids, dtype=np.int64)]
             for n, ids in zip(Primitives._fields, p)]
    return list(parts[0] + ", " + parts[1] + ", " + parts[2])


def _decode(ids: np.ndarray, dirs: np.ndarray, values: np.ndarray) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64)
    k = np.maximum(ids - 1, 0)
    vec = dirs[k // len(values)] * values[k % len(values)][:, None]
    return np.where((ids > 0)[:, None], vec, 0.0)


def compose(p: Primitives, spec: PrimitiveSpec | None = None) -> np.ndarray:
    """Primitives -> (N, 7) float32 canonical actions at the bins' representative values."""
    spec = spec or PrimitiveSpec()
    for name, ids, n in zip(Primitives._fields, p, spec.sizes().values()):
        ids = np.asarray(ids)
        if ids.size and (ids.min() < 0 or ids.max() >= n):
            raise ValueError(f"{name} ids must be in [0, {n}), got range [{ids.min()}, {ids.max()}]")
    t = _decode(p.translation, spec._tdirs, spec.translation_values)
    r = np.radians(_decode(p.rotation, spec._rdirs, spec.rotation_values))
    g = np.asarray(p.gripper, dtype=np.float64)[:, None]
    return np.concatenate([t, r, g], axis=1).astype(np.float32)
