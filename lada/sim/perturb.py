"""Seeded visual perturbations of the render path, for robustness evaluation (``docs/robustness.md``).

A perturbation is ``family:magnitude`` (``camera:0.05``). Each family writes a few *visual* fields
of the MuJoCo model and nothing the physics reads, so a perturbed episode steps exactly as the
unperturbed one under the same actions (``tests/test_perturb.py`` checks the state trajectory bit
for bit) and only its frames change:

=============== ====================================== ============= ==================================
family          what changes                           magnitude     model fields written
=============== ====================================== ============= ==================================
``camera``      the policy camera's position, moved    metres,       ``cam_pos``
                by ``m`` in a random direction         (0, 0.2]
``camera_rot``  the policy camera's orientation,       radians,      ``cam_quat``
                turned by ``m`` about a random axis    (0, 0.5]
``light``       every light's intensity (and the       relative,     ``light_diffuse``,
                headlight's), scaled by a factor       (0, 0.9]      ``light_specular``, headlight
                drawn uniformly in [1-m, 1+m]
``light_dir``   every light's direction, turned by     radians,      ``light_dir``
                ``m`` about a random perpendicular     (0, 1.5]
``table_color`` the table's (a floor scene: the        blend weight, ``geom_rgba``
                floor's) colour, blended towards one   (0, 1]
                random colour: (1-m)·c + m·c_random
``object_color`` each movable object's colour, blended blend weight, ``geom_rgba``
                towards its own random colour          (0, 1]
=============== ====================================== ============= ==================================

Colours are written per geom (``geom_rgba``), never into a material, which several bodies may share:
MuJoCo draws a geom that has a material in the material's colour only while the geom's own rgba is
the default (0.5, 0.5, 0.5, 1), so the blend starts from the colour actually drawn. A textured
surface (the table's wood) is drawn as its texture times that colour, so the colour families tint
textures too. Fixtures (cabinets, stoves), walls and the robot keep their colours.

Per episode (:class:`Perturber`): the fields are restored to the model's own values, then each
family draws from its own generator, seeded from the episode's identity (suite, task id, init
index, protocol seed) and the family's name (:func:`episode_rng`). So an episode's perturbation does
not depend on which episodes ran before it on the same env, nor on the other families chosen, and a
larger magnitude moves along the same random direction. Evaluation only: demonstrations are never
perturbed.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np


@dataclass(frozen=True)
class VisualScene:
    """What the families may touch in one MuJoCo model (``mujoco.MjModel``): the policy camera's id,
    the table's geom ids, and one geom-id array per movable object."""

    model: Any
    camera: int
    table_geoms: np.ndarray
    object_geoms: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class Family:
    name: str
    unit: str
    max_magnitude: float
    fields: tuple[str, ...]            # model fields the family writes (snapshotted and restored)
    doc: str
    apply: Callable[[VisualScene, np.random.Generator, float], None]


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.array([1.0, 0.0, 0.0])


def _camera(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    scene.model.cam_pos[scene.camera] += m * _unit(rng.standard_normal(3))


def _camera_rot(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    import mujoco

    axis = _unit(rng.standard_normal(3))
    dq = np.zeros(4)
    mujoco.mju_axisAngle2Quat(dq, axis, m)
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, scene.model.cam_quat[scene.camera].copy(), dq)      # about the camera's own axes
    scene.model.cam_quat[scene.camera] = q / np.linalg.norm(q)


def _light(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    f = 1.0 + m * float(rng.uniform(-1.0, 1.0))
    model = scene.model
    model.light_diffuse[:] *= f
    model.light_specular[:] *= f
    head = model.vis.headlight
    head.diffuse, head.specular, head.ambient = (np.asarray(head.diffuse) * f, np.asarray(head.specular) * f,
                                                 np.asarray(head.ambient) * f)


def _light_dir(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    for i in range(scene.model.nlight):
        d = _unit(np.asarray(scene.model.light_dir[i], dtype=np.float64))
        v = rng.standard_normal(3)
        v = _unit(v - (v @ d) * d)                     # a random axis perpendicular to the direction
        scene.model.light_dir[i] = _unit(d * math.cos(m) + np.cross(v, d) * math.sin(m))


_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


def drawn_rgba(model: Any, geom: int) -> np.ndarray:
    """The colour MuJoCo draws a geom in: its material's while its own rgba is the default."""
    mat = int(model.geom_matid[geom])
    if mat >= 0 and np.array_equal(model.geom_rgba[geom], _DEFAULT_RGBA):
        return np.array(model.mat_rgba[mat], dtype=np.float64)
    return np.array(model.geom_rgba[geom], dtype=np.float64)


def _blend(model: Any, geoms: np.ndarray, colour: np.ndarray, m: float) -> None:
    for g in geoms:
        rgba = drawn_rgba(model, int(g))
        rgba[:3] = (1.0 - m) * rgba[:3] + m * colour
        if np.array_equal(rgba.astype(np.float32), _DEFAULT_RGBA):   # would read as "use the material"
            rgba[0] += 1e-3
        model.geom_rgba[g] = rgba


def _table_color(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    _blend(scene.model, scene.table_geoms, rng.uniform(0.0, 1.0, 3), m)


def _object_color(scene: VisualScene, rng: np.random.Generator, m: float) -> None:
    for geoms in scene.object_geoms:                   # one draw per object, in the env's object order
        _blend(scene.model, geoms, rng.uniform(0.0, 1.0, 3), m)


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("camera", "m", 0.2, ("cam_pos",), "policy camera position offset, random direction", _camera),
    Family("camera_rot", "rad", 0.5, ("cam_quat",), "policy camera rotation about a random axis", _camera_rot),
    Family("light", "relative", 0.9, ("light_diffuse", "light_specular", "headlight"),
           "light intensity scaled by a factor in [1-m, 1+m]", _light),
    Family("light_dir", "rad", 1.5, ("light_dir",), "each light's direction turned by m", _light_dir),
    Family("table_color", "blend", 1.0, ("geom_rgba",), "table (or floor) colour blended towards a random one",
           _table_color),
    Family("object_color", "blend", 1.0, ("geom_rgba",), "each movable object's colour blended towards a random one",
           _object_color),
)}


@dataclass(frozen=True)
class Perturbation:
    family: str
    magnitude: float

    def __str__(self) -> str:
        return f"{self.family}:{self.magnitude:g}"


def parse(spec: "str | Perturbation") -> Perturbation:
    """``"family:magnitude"`` -> :class:`Perturbation`; a bad family or magnitude raises one line."""
    if isinstance(spec, Perturbation):
        spec = str(spec)
    if not isinstance(spec, str):
        raise ValueError(f"perturbation {spec!r}: expected 'family:magnitude', e.g. camera:0.05")
    name, sep, mag = spec.strip().partition(":")
    fam = FAMILIES.get(name.strip())
    if fam is None:
        raise ValueError(f"perturbation {spec!r}: unknown family {name.strip()!r}; known: {', '.join(FAMILIES)}")
    if not sep:
        raise ValueError(f"perturbation {spec!r}: needs a magnitude, e.g. {fam.name}:{fam.max_magnitude / 4:g} "
                         f"({fam.unit}, in (0, {fam.max_magnitude:g}])")
    try:
        m = float(mag)
    except ValueError:
        m = float("nan")
    if not (math.isfinite(m) and 0.0 < m <= fam.max_magnitude):
        raise ValueError(f"perturbation {spec!r}: {fam.name} magnitude must be a number in "
                         f"(0, {fam.max_magnitude:g}] ({fam.unit}), got {mag.strip()!r}")
    return Perturbation(fam.name, m)


def canonical(specs: "str | Perturbation | Iterable[str | Perturbation] | None") -> tuple[str, ...]:
    """Specs -> their canonical strings, sorted by family (the families are independent, so the order
    given does not matter); a family given twice raises."""
    if specs is None:
        return ()
    if isinstance(specs, (str, Perturbation)):
        specs = [specs]
    parsed = [parse(s) for s in specs]
    names = [p.family for p in parsed]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"perturbation family given twice: {', '.join(twice)}")
    return tuple(str(p) for p in sorted(parsed, key=lambda p: p.family))


def episode_rng(family: str, suite: str, task_id: int, init_index: int, seed: int) -> np.random.Generator:
    """The generator of one family in one episode, from the episode's identity."""
    blob = json.dumps(["lada.sim.perturb", family, suite, int(task_id), int(init_index), int(seed)])
    return np.random.default_rng(int.from_bytes(hashlib.sha256(blob.encode()).digest()[:8], "little"))


def scene_geoms(model: Any, object_bodies: Iterable[str]) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """(table geom ids, one geom-id array per object body's subtree). The table: every geom under a
    body whose name contains ``table``; in a scene without one (objects on the floor) the ``floor`` geom."""
    import mujoco

    def subtree(root: int) -> np.ndarray:
        inside = np.zeros(model.nbody, dtype=bool)
        for b in range(model.nbody):          # parents come before children in MuJoCo's body order
            inside[b] = b == root or (b > 0 and inside[model.body_parentid[b]])
        return np.flatnonzero(inside[model.geom_bodyid])

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]
    table = [subtree(b) for b in range(1, model.nbody) if "table" in names[b]]
    tg = np.unique(np.concatenate(table)) if table else np.zeros(0, dtype=int)
    if not len(tg):
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        tg = np.array([floor] if floor >= 0 else [], dtype=int)
    objs = []
    for body in object_bodies:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if b < 0:
            raise ValueError(f"object body {body!r} not in the model")
        objs.append(subtree(b))
    return tg, tuple(objs)


class _Snapshot:
    """The model's own values of the fields the families write."""

    def __init__(self, model: Any) -> None:
        self.arrays = {f: np.array(getattr(model, f), copy=True)
                       for f in ("cam_pos", "cam_quat", "light_diffuse", "light_specular", "light_dir", "geom_rgba")}
        h = model.vis.headlight
        self.headlight = (np.array(h.diffuse), np.array(h.specular), np.array(h.ambient))

    def restore(self, model: Any) -> None:
        for f, v in self.arrays.items():
            getattr(model, f)[:] = v
        h = model.vis.headlight
        h.diffuse, h.specular, h.ambient = (v.copy() for v in self.headlight)


class Perturber:
    """One env's perturbations: :meth:`configure` sets them (and the protocol seed), :meth:`apply`
    restores the model's own visual fields and applies them for one episode. Configured with none,
    the model is left as built (restored, if a perturbation had been applied)."""

    def __init__(self, scene: VisualScene) -> None:
        self.scene = scene
        self.perturbations: tuple[Perturbation, ...] = ()
        self.seed = 0
        self._snapshot: _Snapshot | None = None

    def configure(self, specs: Iterable[str] | None, seed: int) -> None:
        self.perturbations = tuple(parse(s) for s in canonical(specs))
        self.seed = int(seed)
        if not self.perturbations:
            self.restore()

    def restore(self) -> None:
        if self._snapshot is not None:
            self._snapshot.restore(self.scene.model)

    def apply(self, suite: str, task_id: int, init_index: int) -> None:
        """Restore, then apply every configured family with its episode generator. Call ``mj_forward``
        before rendering (camera and light poses are derived from these fields there)."""
        if not self.perturbations:
            self.restore()
            return
        if self._snapshot is None:
            self._snapshot = _Snapshot(self.scene.model)
        self._snapshot.restore(self.scene.model)
        for p in self.perturbations:
            FAMILIES[p.family].apply(self.scene, episode_rng(p.family, suite, task_id, init_index, self.seed),
                                     p.magnitude)
