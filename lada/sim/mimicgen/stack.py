"""Stack (D0/D1): the red cube (A, 4 cm) onto the green cube (B, 5 cm). Same assets as robosuite's Stack."""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.mimicgen.base_env import MimicGenEnv, register_family

CUBE_HALF = {"cubeA": 0.02, "cubeB": 0.025, "cubeC": 0.02}
_WOOD = {"cubeA": ("WoodRed", (1, 0, 0, 1)), "cubeB": ("WoodGreen", (0, 1, 0, 1)), "cubeC": ("WoodBlue", (0, 0, 1, 1))}


def make_cube(name: str) -> Any:
    from robosuite.models.objects import BoxObject
    from robosuite.utils.mjcf_utils import CustomMaterial

    tex, rgba = _WOOD[name]
    mat = CustomMaterial(texture=tex, tex_name=f"{name}_tex", mat_name=f"{name}_mat", tex_attrib={"type": "cube"},
                         mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"})
    h = CUBE_HALF[name]
    return BoxObject(name=name, size_min=[h, h, h], size_max=[h, h, h], rgba=list(rgba), material=mat)


def on_top(env: MimicGenEnv, top: str, bottom: str, xy_tol: float = 0.02) -> bool:
    """``top`` rests on ``bottom``: centred within ``xy_tol``, at stacking height (±1 cm), touching."""
    pa, pb = env.body_pos(top), env.body_pos(bottom)
    dz = pa[2] - pb[2] - CUBE_HALF[top] - CUBE_HALF[bottom]
    return bool(np.linalg.norm(pa[:2] - pb[:2]) < xy_tol and abs(dz) < 0.01 and env.touching(top, bottom))


@register_family("Stack")
class StackEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {n: make_cube(n) for n in ("cubeA", "cubeB")}

    def _check_success(self) -> bool:
        return on_top(self, "cubeA", "cubeB") and not self.grasping("cubeA")
