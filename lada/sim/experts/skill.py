"""What a skill of the scripted LIBERO experts is.

A skill serves one BDDL goal predicate (pick ``a`` and put it in ``b``, open a drawer, ...). The
expert calls :meth:`Skill.step` once per env step with the live env and the shared
:class:`~lada.sim.experts.hand.Hand`; it returns the OSC_POSE action (7,) and whether the skill is
finished, after which the expert moves on to the next skill. A skill plans from privileged state
on its first step, so it is built from names alone (:func:`lada.sim.experts.dispatch.plan_skills`
needs no env). Every skill here is a small state machine over named phases: :class:`Phased`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol

import numpy as np

from lada.sim.experts.hand import Hand


class Skill(Protocol):
    """One goal predicate's controller: ``step(env, hand) -> (action (7,), finished)``."""

    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]: ...


class Phased(ABC):
    """Phase bookkeeping shared by the skills: phase name, steps in phase, stall detection.

    A subclass starts in phase ``"plan"``, increments ``t`` at each :meth:`step` and changes
    phase with :meth:`_go` (which restarts ``t`` and the hand's integral term).
    """

    def __init__(self) -> None:
        self.phase, self.t = "plan", 0
        self.prev: np.ndarray | None = None

    @abstractmethod
    def step(self, env: Any, hand: Hand) -> tuple[np.ndarray, bool]:
        """The next action (7,) and whether the skill is finished."""

    def _go(self, phase: str, hand: Hand) -> None:
        self.phase, self.t, self.prev = phase, 0, None
        hand.reset_integral()

    def _stalled(self, hand: Hand, after: int = 8, eps: float = 0.0008) -> bool:
        """True once the hand has been ``after`` steps in this phase and moved < ``eps`` since the last call."""
        p = hand.pos()
        moved = np.inf if self.prev is None else np.linalg.norm(p - self.prev)
        self.prev = p
        return self.t > after and moved < eps
