"""Coffee (D0/D1): put the pod into the machine's holder and close the hinged lid."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lada.sim.mimicgen import assets
from lada.sim.mimicgen.base_env import MimicGenEnv, register_family

LID_CLOSED_MAX = math.radians(15.0)


@register_family("Coffee")
class CoffeeEnv(MimicGenEnv):
    def _make_objects(self) -> dict[str, Any]:
        return {"machine": assets.xml_object(assets.coffee_machine_xml(), "machine", fixed=True),
                "pod": assets.xml_object(assets.pod_xml(), "pod", fixed=False)}

    def _setup_references(self) -> None:
        super()._setup_references()
        self.lid_qpos = self.sim.model.get_joint_qpos_addr("machine_lid_hinge")

    def _reset_articulations(self) -> None:
        self.sim.data.qpos[self.lid_qpos] = assets.LID_OPEN

    def lid_angle(self) -> float:
        return float(self.sim.data.qpos[self.lid_qpos])

    def pod_in_holder(self) -> bool:
        """Radial: pod axis within the cup's clearance (+4 mm); vertical: pod bottom on the cup floor."""
        holder, pod = self.site_pos("machine", "holder"), self.body_pos("pod")
        radial = np.linalg.norm(pod[:2] - holder[:2])
        return bool(radial < assets.CUP_INNER_R - assets.POD_R + 0.004 and -0.005 < pod[2] - holder[2] < 0.01)

    def _check_success(self) -> bool:
        return self.pod_in_holder() and self.lid_angle() < LID_CLOSED_MAX
