"""The :class:`SimEnv` wrapper of one MimicGen variant.

:class:`MimicGenSimEnv` is the contract the evaluator and demo writer use: actions in OSC_POSE env
units, frames through :mod:`lada.sim.render` (state -> ``mj_forward`` -> render), robosuite's own
camera observations off. Its robosuite env is the variant's family class, which the family
modules imported here register in :data:`lada.sim.mimicgen.base_env.FAMILY_ENVS`.
"""

from __future__ import annotations

import contextlib
import io
import os
from typing import Any

import numpy as np

from lada.sim.base import TaskSpec
# The family modules register their env classes in FAMILY_ENVS when imported.
from lada.sim.mimicgen import coffee, cube_box, stack, stack_three, three_piece_assembly, threading_env  # noqa: F401
from lada.sim.mimicgen.base_env import FAMILY_ENVS, MimicGenEnv
from lada.sim.mimicgen.init_states import load_init_states
from lada.sim.mimicgen.variants import get_variant
from lada.sim.scene_env import RobosuiteSceneMixin


class MimicGenSimEnv(RobosuiteSceneMixin):
    """One MimicGen variant as a :class:`lada.sim.base.SimEnv`. ``raw`` is the robosuite env."""

    def __init__(self, task: TaskSpec, **render_options: Any) -> None:
        from lada.sim.render import RenderConfig

        os.environ.setdefault("MUJOCO_GL", "egl")
        self.task = task
        self.spec = get_variant(task.suite)
        opts = {"camera": task.protocol.camera, "image_size": task.protocol.image_size, **render_options}
        self.render_cfg = RenderConfig.from_options(**opts)
        with contextlib.redirect_stdout(io.StringIO()):
            self._env = FAMILY_ENVS[self.spec.family](self.spec)
        self.init_states = load_init_states(task.suite)
        self.num_inits = int(self.init_states["robot_qpos"].shape[0])
        self._renderer: Any = None
        self._perturber: Any = None
        self.init_index: int | None = None

    @property
    def raw(self) -> MimicGenEnv:
        return self._env

    @property
    def sim(self) -> Any:
        return self._env.sim

    def init_state(self, i: int) -> dict[str, np.ndarray]:
        if not 0 <= i < self.num_inits:
            raise IndexError(f"{self.task.suite}: init index {i} outside [0, {self.num_inits})")
        return {k: v[i] for k, v in self.init_states.items()}

    def reset(self, init_index: int) -> None:
        self._env.set_pending_init(self.init_state(init_index))
        self._reset_raw()
        self.init_index = init_index
        self._perturb_episode(init_index)

    def reset_random(self, seed: int) -> None:
        """Reset to a fresh scene drawn from ``seed`` (demonstrations: any number of distinct scenes).

        The draw uses the salted stream ``[DEMO_SALT, seed]``, never the evaluation file's seed, so
        training scenes are not the 50 evaluation scenes.
        """
        from lada.sim.mimicgen.init_states import DEMO_SALT, sample_init_states

        one = sample_init_states(self.task.suite, 1, [DEMO_SALT, int(seed)])
        self._env.set_pending_init({k: v[0] for k, v in one.items()})
        self._reset_raw()
        self.init_index = None
        self._perturb_episode(None)          # demonstration scenes are never perturbed

    def _movable_bodies(self) -> list[str]:
        """The objects that are not fixtures: the ones ``object_color`` tints."""
        return [self._env.objects[p.name].root_body for p in self.spec.placements if not p.fixed]

    def step(self, action: np.ndarray) -> bool:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task.suite}: action must be a finite (7,) array, got {a}")
        self._step_raw(a)
        return self.success()

    def _get_renderer(self) -> Any:
        if self._renderer is None:
            from lada.sim.render import SceneRenderer

            self._renderer = SceneRenderer(self.sim.model._model, self.render_cfg)
        return self._renderer

    def render(self) -> dict[str, np.ndarray]:
        """camera -> (H, W, 3) uint8 in the policy's orientation, of the current state."""
        self.sim.forward()
        return self._get_renderer().render(self.sim.data._data)

    def render_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return self._get_renderer().render_state(self.sim.data._data, state)

    def success(self) -> bool:
        return bool(self._env._check_success())
