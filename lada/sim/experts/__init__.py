"""Scripted LIBERO experts from privileged state, one skill per BDDL goal predicate.

- :mod:`~lada.sim.experts.dispatch`: the expert of a task (:func:`make_libero_expert`): its goal
  predicates as a sequence of skills (:func:`plan_skills`);
- :mod:`~lada.sim.experts.skill`: what a skill is (:class:`Skill`) and the phase bookkeeping the
  skills share (:class:`Phased`);
- :mod:`~lada.sim.experts.hand`: the :class:`Hand`, OSC_POSE control of the Panda every skill acts through;
- the skills: :mod:`~lada.sim.experts.pick_place` (``On``/``In``), :mod:`~lada.sim.experts.articulated`
  (drawers, stove knobs, hinged doors), :mod:`~lada.sim.experts.push` (a plate slid across the
  table), :mod:`~lada.sim.experts.insert` (``In`` an enclosure from the side);
- :mod:`~lada.sim.experts.geom`: privileged collision geometry, grasp candidates, push paths.

Each module imports only the ones listed after it here (``dispatch`` the skills, a skill the hand
and ``geom``), never one that imports it back.
"""

from lada.sim.experts.articulated import DoorClose, Drawer, Knob
from lada.sim.experts.dispatch import LiberoExpert, make_libero_expert, plan_skills
from lada.sim.experts.hand import Hand
from lada.sim.experts.insert import InsertPlace
from lada.sim.experts.pick_place import PickPlace
from lada.sim.experts.push import Push
from lada.sim.experts.skill import Phased, Skill

__all__ = ["DoorClose", "Drawer", "Hand", "InsertPlace", "Knob", "LiberoExpert", "Phased", "PickPlace",
           "Push", "Skill", "make_libero_expert", "plan_skills"]
