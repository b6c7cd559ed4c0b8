"""Scripted LIBERO experts from privileged state, composed per task from its BDDL goal predicates.

A task's goal (``parsed_problem["goal_state"]``, e.g. ``[["in", "alphabet_soup_1",
"basket_1_contain_region"]]``) becomes a list of skills (:mod:`lada.sim.experts.skill`):
``On``/``In`` -> pick and place (:mod:`~lada.sim.experts.pick_place`; ``In`` a closed drawer opens
it first; ``In`` an enclosure too low for a top-down place -> in from the side,
:mod:`~lada.sim.experts.insert`; ``On`` a table region, for a plate too wide and flat to pick ->
slide it there, :mod:`~lada.sim.experts.push`), ``Open``/``Close`` a drawer -> pull its handle bar
/ push it shut, ``Close`` a hinged door -> push it along its arc, ``TurnOn``/``TurnOff`` -> turn a
stove knob (:mod:`~lada.sim.experts.articulated`). Skills run opening first, then knobs, placing,
and closing last. New tasks need no new code where their predicates are covered; an uncovered one
(``Open`` a hinged door) raises naming it. Every skill emits the 7-D OSC_POSE action a policy
emits through the shared :class:`~lada.sim.experts.hand.Hand`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lada.sim.base import TaskSpec
from lada.sim.experts.articulated import DoorClose, Drawer, Knob, joint_of
from lada.sim.experts.hand import Hand
from lada.sim.experts.insert import InsertPlace, needs_side_entry
from lada.sim.experts.pick_place import PickPlace
from lada.sim.experts.push import Push, is_pushable
from lada.sim.experts.skill import Skill


class LiberoExpert:
    """:class:`lada.sim.base.Expert` for one LIBERO task: its goal predicates as a skill sequence."""

    def __init__(self, task: TaskSpec) -> None:
        self.task = task
        self.skills: list[Skill] = []
        self.hand: Hand | None = None

    def reset(self, env: Any) -> None:
        self.hand = Hand(env)
        self.skills = plan_skills(env.raw.parsed_problem["goal_state"], self.task, env.raw)
        self.k = 0

    def act(self, env: Any) -> np.ndarray:
        """The next OSC_POSE action (7,)."""
        assert self.hand is not None, "call reset(env) first"
        while self.k < len(self.skills):
            a, finished = self.skills[self.k].step(env, self.hand)
            if finished:
                self.k += 1
            return a
        return self.hand.action(self.hand.pos(), None, -1.0)   # all skills done: hold still


# Skill order: open what must be opened, turn knobs before pots sit next to them, place, then close
# (a drawer or microwave is closed only after the object is in it).
_ORDER = {"open": 0, "turnon": 1, "turnoff": 1, "on": 2, "in": 2, "close": 3}


def plan_skills(goal: list[list[str]], task: TaskSpec, raw: Any = None) -> list[Skill]:
    """BDDL goal predicates -> skills; raises naming the predicate when one is not covered.

    With the env's ``raw`` domain, ``In`` a closed drawer's region first opens that drawer.
    """
    skills: list[Skill] = []
    preds = sorted(goal, key=lambda p: _ORDER.get(p[0].lower(), 9))   # stable: BDDL order within a kind
    opened: set[str] = set()
    on_targets = [p[2] for p in preds if p[0].lower() == "on" and len(p) == 3]
    for pred in preds:
        name = pred[0].lower()
        if name in ("on", "in") and len(pred) == 3:
            tgt = pred[2]
            if (name == "in" and raw is not None and tgt in raw.object_sites_dict
                    and raw.object_sites_dict[tgt].joints and tgt not in opened
                    and _is_drawer(raw, tgt) and not raw.object_states_dict[tgt].is_open()):
                skills.append(Drawer(tgt, want_open=True))
                opened.add(tgt)
            if name == "on" and raw is not None and is_pushable(raw, pred[1], tgt):
                skills.append(Push(pred[1], tgt))
            elif name == "in" and raw is not None and needs_side_entry(raw, pred[1], tgt):
                skills.append(InsertPlace(pred[1], tgt))
            else:
                placed = sum(1 for sk in skills if isinstance(sk, PickPlace) and sk.target == tgt)
                slot = (placed, on_targets.count(tgt)) if name == "on" else (0, 1)
                skills.append(PickPlace(pred[1], tgt, slot))
        elif name in ("open", "close") and len(pred) == 2 and _is_drawer(raw, pred[1]):
            skills.append(Drawer(pred[1], want_open=name == "open"))
            opened.add(pred[1])
        elif name == "close" and len(pred) == 2:
            skills.append(DoorClose(pred[1]))
        elif name in ("turnon", "turnoff") and len(pred) == 2:
            skills.append(Knob(pred[1], want_on=name == "turnon"))
        else:
            raise NotImplementedError(f"{task.suite} task {task.task_id} ({task.name}): no expert skill "
                                      f"for predicate {pred}")
    return skills


def _is_drawer(raw: Any, name: str) -> bool:
    """True when ``name``'s articulation is a slide joint (a drawer), False for a hinge (a door)."""
    if raw is None:
        return True
    jid, _ = joint_of(raw, name)
    return int(raw.sim.model._model.jnt_type[jid]) == 2


def make_libero_expert(task: TaskSpec) -> LiberoExpert:
    return LiberoExpert(task)
