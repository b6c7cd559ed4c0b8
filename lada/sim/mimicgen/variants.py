"""The nine MimicGen task variants as data: object placement ranges (D0/D1), instructions, horizons;
and the real-world experiment's simulated twin (:data:`TWIN_VARIANTS`, ``docs/robustness.md``).

Positions are offsets on the table top in metres (the table top centre is the origin), yaw in
radians, following the published MimicGen specifications (see issue 4). Nothing here imports a
simulator, so the registry and the init-state sampler stay cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lada.sim.base import EvalProtocol

PI = math.pi
TABLE_TOP = (0.0, 0.0, 0.8)            # robosuite TableArena offset used by every family
# robosuite 1.4.0 Panda.init_qpos (checked by tests/test_mimicgen.py) and its default joint noise.
PANDA_INIT_QPOS = (0.0, PI / 16.0, 0.0, -PI / 2.0 - PI / 3.0, 0.0, PI - 0.2, PI / 4)
ROBOT_QPOS_NOISE = 0.02                # robosuite's "default" gaussian initialization_noise magnitude

# The Phoenix protocol of DESIGN.md: horizon 500, action chunks of 4, 84x84 agentview. Objects are
# placed resting on the table (not dropped), so no settling no-op steps are needed.
EVAL_MAX_STEPS = 500
NUM_WAIT_STEPS = 0


@dataclass(frozen=True)
class Placement:
    """Where one object may start. ``z``: height of the object's frame above the table top."""

    name: str
    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float]
    z: float
    radius: float                     # horizontal clearance radius for non-overlap
    fixed: bool = False               # fixture (machine, tripod, base): a locked planar joint

    def __post_init__(self) -> None:
        for k in ("x", "y", "yaw"):
            lo, hi = getattr(self, k)
            if lo > hi:
                raise ValueError(f"Placement {self.name}: {k} range ({lo}, {hi}) is reversed")
        if self.radius <= 0:
            raise ValueError(f"Placement {self.name}: radius must be positive")


@dataclass(frozen=True)
class VariantSpec:
    name: str
    family: str                       # Coffee | Stack | StackThree | Threading | ThreePieceAssembly
    instruction: str
    demo_horizon: int
    camera: str
    placements: tuple[Placement, ...]

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"variant {self.name}: unknown family {self.family!r}")
        names = [p.name for p in self.placements]
        if len(set(names)) != len(names):
            raise ValueError(f"variant {self.name}: duplicate object names {names}")

    def protocol(self) -> EvalProtocol:
        return EvalProtocol(max_steps=EVAL_MAX_STEPS, num_wait_steps=NUM_WAIT_STEPS, action_chunk=4,
                            image_size=84, camera=self.camera)


FAMILIES = ("Coffee", "Stack", "StackThree", "Threading", "ThreePieceAssembly", "CubeInBox")
INSTRUCTIONS = {
    "Coffee": "make coffee",
    "Stack": "stack the red block on top of the green block",
    "StackThree": "stack the blocks in the order of blue, red, and green from top to bottom",
    "Threading": "insert the needle into the needle hole",
    "ThreePieceAssembly": "stack the three pieces",
    "CubeInBox": "put the red cube in the box",
}
FULL_YAW = (0.0, 2 * PI)


def _stack(name: str, r: float, camera: str) -> VariantSpec:
    return VariantSpec(name, "Stack", INSTRUCTIONS["Stack"], 400, camera, (
        Placement("cubeA", (-r, r), (-r, r), FULL_YAW, 0.02, 0.03),
        Placement("cubeB", (-r, r), (-r, r), FULL_YAW, 0.025, 0.036),
    ))


def _stack_three(name: str, r: float, camera: str) -> VariantSpec:
    return VariantSpec(name, "StackThree", INSTRUCTIONS["StackThree"], 400, camera, (
        Placement("cubeA", (-r, r), (-r, r), FULL_YAW, 0.02, 0.03),
        Placement("cubeB", (-r, r), (-r, r), FULL_YAW, 0.025, 0.036),
        Placement("cubeC", (-r, r), (-r, r), FULL_YAW, 0.02, 0.03),
    ))


def _coffee(name: str, d1: bool) -> VariantSpec:
    if d1:
        machine = Placement("machine", (0.05, 0.15), (-0.2, -0.1), (-PI / 6, PI / 3), 0.0, 0.11, fixed=True)
        pod = Placement("pod", (-0.2, 0.05), (0.17, 0.3), FULL_YAW, 0.0, 0.03)
    else:
        machine = Placement("machine", (0.0, 0.0), (-0.1, -0.1), (-PI / 6, -PI / 6), 0.0, 0.11, fixed=True)
        pod = Placement("pod", (-0.13, -0.07), (0.17, 0.23), FULL_YAW, 0.0, 0.03)
    return VariantSpec(name, "Coffee", INSTRUCTIONS["Coffee"], 400, "agentview", (machine, pod))


def _tpa(name: str, d1: bool) -> VariantSpec:
    b = (-0.22, 0.22) if d1 else (0.0, 0.0)
    return VariantSpec(name, "ThreePieceAssembly", INSTRUCTIONS["ThreePieceAssembly"], 500, "agentview", (
        Placement("base", b, b, (0.0, 0.0), 0.0, 0.08, fixed=True),
        Placement("piece1", (-0.22, 0.22), (-0.22, 0.22), (PI / 2, PI / 2), 0.0, 0.05),
        Placement("piece2", (-0.22, 0.22), (-0.22, 0.22), (PI / 2, PI / 2), 0.0, 0.045),
    ))


VARIANTS: dict[str, VariantSpec] = {v.name: v for v in (
    _coffee("Coffee_D0", False), _coffee("Coffee_D1", True),
    _stack("Stack_D0", 0.08, "agentview"), _stack("Stack_D1", 0.2, "agentview_full"),
    _stack_three("StackThree_D0", 0.10, "agentview"), _stack_three("StackThree_D1", 0.20, "agentview_full"),
    VariantSpec("Threading_D0", "Threading", INSTRUCTIONS["Threading"], 400, "agentview", (
        Placement("needle", (-0.2, -0.05), (0.15, 0.25), (-2 * PI / 3, -PI / 3), 0.0, 0.07),
        Placement("tripod", (0.0, 0.0), (-0.15, -0.15), (PI / 2, PI / 2), 0.0, 0.08, fixed=True),
    )),
    _tpa("ThreePieceAssembly_D0", False), _tpa("ThreePieceAssembly_D1", True),
)}


def _cube_in_box(name: str, cube_x: tuple[float, float], cube_y: tuple[float, float],
                 box_x: tuple[float, float], box_y: tuple[float, float], box_yaw: tuple[float, float]) -> VariantSpec:
    return VariantSpec(name, "CubeInBox", INSTRUCTIONS["CubeInBox"], 300, "agentview", (
        Placement("cubeA", cube_x, cube_y, FULL_YAW, 0.02, 0.03),
        Placement("box", box_x, box_y, box_yaw, 0.0, 0.085, fixed=True),
    ))


# The paper's real-robot task (§4.4: grasp a cube, place it in a box, one static third-person
# camera) as a twin on the MimicGen table. The nominal scene varies the cube a little and keeps the
# box where it stands; the two variation families of the paper that move things are their own
# init-state distributions ("object pose": the cube anywhere on the near half, "box placement": the
# box moved and turned), and lighting and object colour are the visual families of lada.sim.perturb.
TWIN_VARIANTS: dict[str, VariantSpec] = {v.name: v for v in (
    _cube_in_box("CubeInBox", (-0.08, 0.0), (-0.16, -0.08), (0.02, 0.02), (0.12, 0.12), (0.0, 0.0)),
    _cube_in_box("CubeInBox_pose", (-0.16, 0.12), (-0.24, 0.0), (0.02, 0.02), (0.12, 0.12), (0.0, 0.0)),
    _cube_in_box("CubeInBox_box", (-0.08, 0.0), (-0.16, -0.08), (-0.12, 0.12), (0.06, 0.2), (-PI / 4, PI / 4)),
)}


def get_variant(name: str) -> VariantSpec:
    """A MimicGen variant or a twin variant by suite name."""
    spec = VARIANTS.get(name) or TWIN_VARIANTS.get(name)
    if spec is None:
        raise KeyError(f"unknown MimicGen variant {name!r}; known: {sorted(VARIANTS) + sorted(TWIN_VARIANTS)}")
    return spec
