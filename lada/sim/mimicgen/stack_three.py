"""StackThree (D0/D1): blue (C) on red (A) on green (B)."""

from __future__ import annotations

from typing import Any

from lada.sim.mimicgen.base_env import MimicGenEnv, register_family
from lada.sim.mimicgen.stack import make_cube, on_top


@register_family("StackThree")
class StackThreeEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {n: make_cube(n) for n in ("cubeA", "cubeB", "cubeC")}

    def _check_success(self) -> bool:
        return (on_top(self, "cubeA", "cubeB") and on_top(self, "cubeC", "cubeA")
                and not self.grasping("cubeA") and not self.grasping("cubeC"))
