"""Our own MimicGen assets, built from MuJoCo primitives (boxes, cylinders, capsules, a hinge).

Every asset's frame sits at the centre of its footprint on the table (z = 0 is its bottom), so a
:class:`~lada.sim.mimicgen.variants.Placement` ``z`` of 0 rests it on the table. Fixtures (coffee
machine, tripod, assembly base) get a *locked* planar joint (slide x, slide y, hinge z with a huge
damping) instead of no joint: their pose is then part of ``qpos``, so robosuite's flattened state
(``sim.get_state().flatten()``) restores a whole scene, fixtures included, through the one render path.
Geometry constants are module-level so experts and success checks read the same numbers.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Any

import numpy as np

# --- coffee machine (frame: cup centre on the table; local +x = back, towards the column) ---
POD_R, POD_H = 0.02, 0.03
CUP_FLOOR_Z = 0.055            # top of the cup floor
CUP_INNER_R = 0.027
CUP_RIM_Z = 0.09
LID_HINGE = (-0.034, 0.0, 0.093)   # front rim: the open lid leans towards the robot
LID_LEN = 0.068
LID_OPEN = 2.0                 # rad; rests on the joint limit under gravity
# --- threading (tripod frame: floor centre; ring axis = local x, needle arrives from local +x) ---
RING_CENTER = (0.0, 0.0, 0.11)
RING_INNER_R = 0.017
NEEDLE_TIP = (0.09, 0.0, 0.012)     # needle frame: the handle's bottom centre; tip along +x
NEEDLE_TAIL = (-0.06, 0.0, 0.012)
NEEDLE_GRASP_Z = 0.017          # fingers must stay clear of the table (they stall on it)
NEEDLE_GRASP_X = -0.015
# --- three-piece assembly ---
BASE_SEAT_Z = 0.02              # piece 1's bottom rests here
PIECE1_HALF, PIECE1_H, PIECE1_SEAT_Z = 0.025, 0.03, 0.03
PIECE2_HALF, PIECE2_H = 0.015, 0.03
# --- the twin's open box (frame: floor centre on the table) ---
BOX_INNER_HALF = 0.05           # a 10 cm square inside: a 4 cm cube fits at any yaw, fingers beside it
BOX_WALL = 0.008
BOX_FLOOR = 0.006               # floor thickness: its top is the cube's resting height
BOX_H = 0.045                   # wall height above the floor

FIXTURE_JOINTS = [
    dict(name="x", type="slide", axis="1 0 0", damping="1e5", armature="1"),
    dict(name="y", type="slide", axis="0 1 0", damping="1e5", armature="1"),
    dict(name="yaw", type="hinge", axis="0 0 1", damping="1e5", armature="1"),
]


def _f(v: Any) -> str:
    return " ".join(f"{x:.6g}" for x in np.atleast_1d(v))


def _box(name: str, pos: Any, half: Any, rgba: Any, quat: Any = (1, 0, 0, 0), **kw: Any) -> str:
    extra = "".join(f' {k}="{v}"' for k, v in kw.items())
    return (f'<geom name="{name}" type="box" pos="{_f(pos)}" size="{_f(half)}" quat="{_f(quat)}" '
            f'rgba="{_f(rgba)}" group="0"{extra}/>')


def _ring(prefix: str, centre: Any, radius: float, n: int, half: Any, rgba: Any, plane: str) -> list[str]:
    """``n`` boxes around a circle: plane "xy" (a cup wall) or "yz" (the tripod's ring, axis x)."""
    ang = np.arange(n) * 2 * math.pi / n
    c = np.asarray(centre, dtype=float)
    out = []
    for i, a in enumerate(ang):
        if plane == "xy":
            pos, quat = c + radius * np.array([math.cos(a), math.sin(a), 0]), (math.cos(a / 2), 0, 0, math.sin(a / 2))
        else:
            pos, quat = c + radius * np.array([0, math.cos(a), math.sin(a)]), (math.cos(a / 2), math.sin(a / 2), 0, 0)
        out.append(_box(f"{prefix}{i}", pos, half, rgba, quat))
    return out


def _doc(body: str, sites: str, top: float, radius: float) -> str:
    return (f'<mujoco model="m"><asset/><worldbody><body><body name="object">{body}{sites}</body>'
            f'<site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>'
            f'<site rgba="0 0 0 0" size="0.005" pos="0 0 {top}" name="top_site"/>'
            f'<site rgba="0 0 0 0" size="0.005" pos="{radius} {radius} 0" name="horizontal_radius_site"/>'
            f'</body></worldbody></mujoco>')


def _site(name: str, pos: Any) -> str:
    return f'<site name="{name}" pos="{_f(pos)}" size="0.003" rgba="0 0 0 0"/>'


def coffee_machine_xml() -> str:
    grey, dark, wall = (0.55, 0.55, 0.58, 1), (0.2, 0.2, 0.22, 1), (0.8, 0.8, 0.82, 1)
    wall_h = (CUP_RIM_Z - CUP_FLOOR_Z) / 2
    parts = [
        _box("pedestal", (0, 0, 0.025), (0.04, 0.04, 0.025), grey),
        f'<geom name="floor" type="cylinder" pos="0 0 {CUP_FLOOR_Z - 0.0025}" size="0.034 0.0025" rgba="{_f(dark)}" group="0"/>',
        *_ring("wall", (0, 0, CUP_FLOOR_Z + wall_h), CUP_INNER_R + 0.0025, 12, (0.0025, 0.0085, wall_h), wall, "xy"),
        _box("column", (0.068, 0, 0.065), (0.03, 0.06, 0.065), grey),
        _box("drip", (0, 0, 0.0025), (0.05, 0.06, 0.0025), dark),
        _site("holder", (0, 0, CUP_FLOOR_Z)),
        # hinge on the front rim; +angle lifts the lid's free end (axis -y)
        f'<body name="lid" pos="{_f(LID_HINGE)}">'
        f'<joint name="lid_hinge" type="hinge" axis="0 -1 0" range="-0.05 {LID_OPEN}" limited="true" damping="0.002" armature="0.0005"/>'
        + _box("lid_plate", (LID_LEN / 2, 0, 0.003), (LID_LEN / 2, 0.036, 0.003), (0.3, 0.3, 0.33, 1), density="300")
        + "</body>",
    ]
    return _doc("".join(parts), "", 0.13, 0.1)


def pod_xml() -> str:
    g = (f'<geom name="shell" type="cylinder" pos="0 0 {POD_H / 2}" size="{POD_R} {POD_H / 2}" '
         f'rgba="0.6 0.35 0.15 1" density="500" friction="1.2 0.005 0.0001" solref="0.001 1" solimp="0.998 0.998 0.001" group="0"/>')
    return _doc(g, "", POD_H, POD_R)


def tripod_xml() -> str:
    c = np.asarray(RING_CENTER)
    metal = (0.45, 0.45, 0.5, 1)
    hub = (0.0, 0.0, c[2] - RING_INNER_R - 0.006)
    legs = [(0, 0.07, 0.0), (0, -0.07, 0.0), (-0.06, 0, 0.0)]
    parts = [f'<geom name="leg{i}" type="capsule" fromto="{_f(hub)} {_f(f)}" size="0.005" rgba="{_f(metal)}" group="0"/>'
             for i, f in enumerate(legs)]
    parts += _ring("ring", c, RING_INNER_R + 0.003, 12, (0.004, 0.003, 0.0065), (0.85, 0.2, 0.2, 1), "yz")
    return _doc("".join(parts), _site("ring_center", c), float(c[2] + 0.03), 0.07)


def needle_xml() -> str:
    tip_len = NEEDLE_TIP[0] - 0.02
    parts = [
        _box("handle", (-0.02, 0, 0.012), (0.04, 0.009, 0.012), (0.2, 0.3, 0.8, 1), density="400",
             friction="1.5 0.005 0.0001"),
        f'<geom name="tip" type="cylinder" pos="{0.02 + tip_len / 2} 0 {NEEDLE_TIP[2]}" size="0.004 {tip_len / 2}" '
        f'quat="0.707107 0 0.707107 0" rgba="0.85 0.85 0.2 1" density="400" group="0"/>',
    ]
    return _doc("".join(parts), _site("tip", NEEDLE_TIP) + _site("tail", NEEDLE_TAIL), 0.024, 0.07)


def _seat_walls(prefix: str, inner: float, thick: float, z0: float, h: float, rgba: Any) -> list[str]:
    c, L = inner + thick / 2, inner + thick
    zc = z0 + h / 2
    return [_box(f"{prefix}px", (c, 0, zc), (thick / 2, L, h / 2), rgba), _box(f"{prefix}nx", (-c, 0, zc), (thick / 2, L, h / 2), rgba),
            _box(f"{prefix}py", (0, c, zc), (L, thick / 2, h / 2), rgba), _box(f"{prefix}ny", (0, -c, zc), (L, thick / 2, h / 2), rgba)]


def base_xml() -> str:
    col = (0.35, 0.25, 0.2, 1)
    parts = [_box("plate", (0, 0, BASE_SEAT_Z / 2), (0.06, 0.06, BASE_SEAT_Z / 2), col),
             *_seat_walls("wall", PIECE1_HALF + 0.004, 0.005, BASE_SEAT_Z, 0.012, col)]
    return _doc("".join(parts), _site("seat", (0, 0, BASE_SEAT_Z)), BASE_SEAT_Z + 0.012, 0.06)


def piece1_xml() -> str:
    col = (0.2, 0.6, 0.8, 1)
    kw = dict(density="400", friction="1.2 0.005 0.0001")
    parts = [_box("body", (0, 0, PIECE1_H / 2), (PIECE1_HALF, PIECE1_HALF, PIECE1_H / 2), col, **kw)]
    inner = PIECE2_HALF + 0.004
    thick = PIECE1_HALF - inner
    parts += [g.replace("/>", ' density="400"/>') for g in _seat_walls("rim", inner, thick, PIECE1_H, 0.01, col)]
    return _doc("".join(parts), _site("seat", (0, 0, PIECE1_SEAT_Z)), PIECE1_H + 0.01, PIECE1_HALF)


def piece2_xml() -> str:
    g = _box("body", (0, 0, PIECE2_H / 2), (PIECE2_HALF, PIECE2_HALF, PIECE2_H / 2), (0.9, 0.55, 0.1, 1),
             density="400", friction="1.2 0.005 0.0001")
    return _doc(g, "", PIECE2_H, PIECE2_HALF)


def box_xml() -> str:
    """The twin's open cardboard box: a floor and four walls around a ``BOX_INNER_HALF`` square."""
    col = (0.62, 0.46, 0.3, 1)
    outer = BOX_INNER_HALF + BOX_WALL
    parts = [_box("floor", (0, 0, BOX_FLOOR / 2), (outer, outer, BOX_FLOOR / 2), col),
             *_seat_walls("wall", BOX_INNER_HALF, BOX_WALL, BOX_FLOOR, BOX_H, col)]
    return _doc("".join(parts), _site("floor", (0, 0, BOX_FLOOR)), BOX_FLOOR + BOX_H, outer)


def xml_object(xml: str, name: str, fixed: bool) -> Any:
    """A robosuite ``MujocoXMLObject`` from an XML string (written to a temp file robosuite parses at once)."""
    from robosuite.models.objects import MujocoXMLObject

    fd, path = tempfile.mkstemp(suffix=".xml")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(xml)
        joints = [dict(j) for j in FIXTURE_JOINTS] if fixed else [dict(type="free", damping="0.0005")]
        # robosuite's idiom: each geom collides in group 0 and is drawn by a group-1 copy (no contact,
        # mass 1e-8), since robosuite cameras hide group 0 (lada.sim.render.scene_option)
        return MujocoXMLObject(path, name=name, joints=joints, obj_type="all", duplicate_collision_geoms=True)
    finally:
        os.unlink(path)
