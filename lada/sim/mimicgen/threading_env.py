"""Threading (D0): thread the needle's tip through the tripod's ring."""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.mimicgen import assets
from lada.sim.mimicgen.base_env import MimicGenEnv, register_family


@register_family("Threading")
class ThreadingEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {"needle": assets.xml_object(assets.needle_xml(), "needle", fixed=False),
                "tripod": assets.xml_object(assets.tripod_xml(), "tripod", fixed=True)}

    def ring(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), axis (3,)) of the ring; the axis is the tripod's local x."""
        return self.site_pos("tripod", "ring_center"), self.body_mat("tripod")[:, 0]

    def _check_success(self) -> bool:
        """The needle's tip has passed the ring plane and the needle crosses it inside the hole."""
        c, axis = self.ring()
        tip, tail = self.site_pos("needle", "tip"), self.site_pos("needle", "tail")
        s_tip, s_tail = float(np.dot(tip - c, axis)), float(np.dot(tail - c, axis))
        if s_tip * s_tail >= 0:
            return False
        cross = tip + (tail - tip) * (s_tip / (s_tip - s_tail))
        return bool(np.linalg.norm(cross - c) < assets.RING_INNER_R)
