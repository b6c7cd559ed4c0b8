"""ThreePieceAssembly (D0/D1): piece 1 into the base's seat, piece 2 into piece 1's seat."""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.mimicgen import assets
from lada.sim.mimicgen.base_env import MimicGenEnv, register_family

XY_TOL, Z_TOL = 0.02, 0.02


@register_family("ThreePieceAssembly")
class ThreePieceAssemblyEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {"base": assets.xml_object(assets.base_xml(), "base", fixed=True),
                "piece1": assets.xml_object(assets.piece1_xml(), "piece1", fixed=False),
                "piece2": assets.xml_object(assets.piece2_xml(), "piece2", fixed=False)}

    def seated(self, piece: str, seat_obj: str) -> bool:
        seat, p = self.site_pos(seat_obj, "seat"), self.body_pos(piece)
        return bool(np.linalg.norm(p[:2] - seat[:2]) < XY_TOL and abs(p[2] - seat[2]) < Z_TOL)

    def _check_success(self) -> bool:
        return (self.seated("piece1", "base") and self.seated("piece2", "piece1")
                and not self.grasping("piece1") and not self.grasping("piece2"))
