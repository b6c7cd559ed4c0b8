"""CubeInBox: the paper's real-robot task (§4.4) as a simulated twin. The red cube (4 cm) goes into
an open box (a fixture; ``lada.sim.mimicgen.assets.box_xml``) seen by the agentview camera."""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.mimicgen import assets
from lada.sim.mimicgen.base_env import MimicGenEnv, register_family
from lada.sim.mimicgen.stack import make_cube


def in_box(env: MimicGenEnv, obj: str = "cubeA", box: str = "box") -> bool:
    """``obj``'s centre inside the box's inner square (in the box's own frame, so a turned box
    counts) and below its rim: the cube lies in the box, whatever its tilt."""
    local = env.body_mat(box).T @ (env.body_pos(obj) - env.body_pos(box))      # (3,) box frame
    inside = bool(np.all(np.abs(local[:2]) < assets.BOX_INNER_HALF))
    return inside and assets.BOX_FLOOR < local[2] < assets.BOX_FLOOR + assets.BOX_H


@register_family("CubeInBox")
class CubeInBoxEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {"cubeA": make_cube("cubeA"), "box": assets.xml_object(assets.box_xml(), "box", fixed=True)}

    def _check_success(self) -> bool:
        return in_box(self) and not self.grasping("cubeA")

