"""What every robosuite-backed SimEnv shares (LIBERO and the MimicGen family): the flat MuJoCo
state, the robot's proprioception, the visual perturbations, the render counter and closing. A
subclass provides ``sim`` (robosuite's MjSim), ``raw`` (the robosuite env), ``_env`` (what it
closes), ``_renderer``, ``render_cfg``, ``task`` and ``_movable_bodies()`` (the bodies whose colour
``object_color`` perturbs)."""

from __future__ import annotations

import contextlib
from typing import Any

import mujoco
import numpy as np

from lada.sim.render import set_flat_state


def _no_forward() -> None:
    pass


@contextlib.contextmanager
def _controller_forward_skipped(sim):
    """``sim.forward()`` a no-op inside: the only caller within ``_pre_action`` is the controller's
    ``update``, and ``_step_raw`` has the state forwarded (``mj_forward`` or ``mj_step1``) before
    each call. An instance attribute shadows ``MjSim.forward`` on this sim alone, and goes even
    when the step raises."""
    sim.forward = _no_forward
    try:
        yield
    finally:
        del sim.forward


class _RobosuiteSubsteps:
    """A control step with robosuite's own ``_pre_action`` on every substep (the goal set on the
    first), where :mod:`lada.sim.substep` does not cover the env: the same interface as its
    controls (``control_step``, ``policy_substep``, ``substeps``)."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def control_step(self, action: np.ndarray, substeps: int) -> None:
        m, d = self.env.sim.model._model, self.env.sim.data._data
        mujoco.mj_forward(m, d)
        self.policy_substep(action)
        mujoco.mj_step(m, d)
        self.substeps(action, substeps - 1)

    def policy_substep(self, action: np.ndarray) -> None:
        self.env._pre_action(action, True)

    def substeps(self, action: np.ndarray, n: int) -> None:
        m, d = self.env.sim.model._model, self.env.sim.data._data
        for _ in range(n):
            mujoco.mj_step1(m, d)
            self.env._pre_action(action, False)
            mujoco.mj_step2(m, d)


class RobosuiteSceneMixin:
    def _reset_raw(self) -> None:
        """robosuite's reset, then each gripper's command state zeroed, as a freshly built env has it.

        robosuite's gripper models integrate their command (``current_action`` moves by ``speed``
        a step towards the sign of the action) and only set it at construction, so with
        ``hard_reset=False`` an episode began from the previous episode's last gripper command:
        a rollout or recording depended on which episode the worker ran before (after a closed-
        gripper episode the next one's first wait step differed by 0.09 in the flat state). Used
        by every reset, it makes an episode a function of its task, init state and actions."""
        self._env.reset()
        for robot in self.raw.robots:
            grippers = robot.gripper.values() if isinstance(robot.gripper, dict) else [robot.gripper]
            for g in grippers:
                g.current_action = np.zeros(g.dof)

    def _step_raw(self, action: np.ndarray, two_phase: bool = True, fast_substeps: bool = True) -> None:
        """One control step of the robosuite env: robosuite 1.4's ``MujocoEnv.step`` less the parts
        whose results nobody reads, bit-for-bit the same simulation (``tests/test_scene_env.py``).

        Each physics substep, robosuite forwards the state, runs the controller (whose ``update``
        forwards the same, unchanged state again before it reads any of it) and ``mj_step`` (a
        third forward, with the new controls, then the integration). ``mj_forward`` only derives
        quantities from the state (the solver's warm start is written by the integrator alone),
        so only the last forward decides the next state. Left out here:

        - Two of the three forwards. A policy step's first substep keeps robosuite's first, before
          the controller: the state may have been written since the last forward (a reset, an
          init state), the controller may skip its update after a reset, and the robot's buffers
          take the eef force sensors (acceleration-stage) on that substep only. Every later
          substep runs ``mj_step1`` (position and velocity stages), the controller, ``mj_step2``
          (actuation, acceleration, constraint, integration): MuJoCo's documented split of
          ``mj_step`` around setting controls, the same stage functions in the same order (no
          control callback is installed). Nothing the controller reads there comes from a later
          stage (site poses, Jacobians and the mass matrix are position-stage; velocities and
          ``qfrc_bias`` velocity-stage) and neither stage reads ``ctrl``, so the controller's own
          forward is skipped (``_controller_forward_skipped``). The split equals ``mj_step`` for
          the Euler and implicit integrators only (``mj_step2`` integrates RK4 with Euler; our
          LIBERO and MimicGen models are Euler): an RK4 model takes the previous loop, which
          keeps the controller's forward and leaves out robosuite's before it after the first
          substep, as ``two_phase=False`` does. One difference remains, in diverged runs only:
          where MuJoCo's instability check resets the data, ``mj_step`` integrates the reset
          state with zeroed controls, ``mj_step2`` with the controller's torques for it.
        - The observables (sampled every substep) and the observation dict: our envs run without
          camera observations and read the robot's state from ``sim`` (``robot_state``).

        - robosuite's Python around the controller: ``fast_substeps`` (the default) runs the
          control step through :mod:`lada.sim.substep`, the same arithmetic on the same operands
          (robosuite's own numba kernels), where robosuite's ``_pre_action`` spent most of the step
          looking things up by name and taking each Jacobian twice. Its compiled form (issue 42)
          runs the later substeps in one numba call that calls ``mj_step1``/``mj_step2`` itself,
          and the policy step's substep as ``mj_step1``, the acceleration stage with the previous
          controls (what robosuite's forward leaves for the robot's force-torque history), the
          control, ``mj_step2``: the second position and velocity stage of robosuite's forward
          and ``mj_step`` derived the same quantities from the same state, so it goes too.

        ``benchmarks/rollout.py --only step`` times robosuite's step, the previous loops and this one.
        Callers still get the env's ``_post_action`` bookkeeping, the only place with side effects
        (LIBERO's object-state updates, robosuite's episode termination flag)."""
        env = self.raw
        if env.done:
            raise ValueError("executing action in terminated episode")
        env.timestep += 1
        sim = env.sim
        m, d = sim.model._model, sim.data._data
        substeps = int(env.control_timestep / env.model_timestep)
        if two_phase and m.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4:
            with _controller_forward_skipped(sim):
                # the controller takes a new goal on a policy step's first substep only
                if fast_substeps:
                    self._substep_control().control_step(action, substeps)
                else:
                    mujoco.mj_forward(m, d)
                    env._pre_action(action, True)
                    mujoco.mj_step(m, d)
                    for _ in range(substeps - 1):
                        mujoco.mj_step1(m, d)
                        env._pre_action(action, False)
                        mujoco.mj_step2(m, d)
        else:
            policy_step = True
            for _ in range(substeps):
                if policy_step:
                    sim.forward()
                env._pre_action(action, policy_step)
                sim.step()
                policy_step = False
        env.cur_time += env.control_timestep
        env._post_action(action)

    _substep: Any = None            # (controller, data, its lada.sim.substep control)

    def _substep_control(self) -> Any:
        """The control of a control step's substeps: :class:`lada.sim.substep.CompiledSubsteps`
        (robosuite's arithmetic compiled: ``benchmarks/rollout.py --only step``), else
        :class:`lada.sim.substep.SubstepControl` (the same in Python) where it covers the env, else
        robosuite's ``_pre_action``. robosuite builds a new controller at every reset, so it is
        rebuilt then."""
        env = self.raw
        controller, data = getattr(env.robots[0], "controller", None), env.sim.data
        cached = self._substep
        if cached is None or cached[0] is not controller or cached[1] is not data:
            from lada.sim.substep import substep_control

            fast = substep_control(env)
            self._substep = cached = (controller, data, fast if fast is not None else _RobosuiteSubsteps(env))
        return cached[2]

    _perturber: Any = None          # lada.sim.perturb.Perturber, built by set_perturbation

    def set_perturbation(self, perturb: Any, seed: int) -> None:
        """Visual perturbations (``"family:magnitude"``, :mod:`lada.sim.perturb`) of the episodes that
        :meth:`reset` starts from now on, each drawn from (suite, task id, init index, ``seed``).
        Only visual model fields change; none (``()``) restores the model's own at the next reset."""
        if not perturb and self._perturber is None:
            return
        if self._perturber is None:
            from lada.sim.perturb import Perturber, VisualScene, scene_geoms

            m = self.sim.model._model
            table, objects = scene_geoms(m, self._movable_bodies())
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.render_cfg.camera)
            self._perturber = Perturber(VisualScene(m, cam, table, objects))
        self._perturber.configure(perturb, seed)

    def _perturb_episode(self, init_index: int | None) -> None:
        """At a reset: the model's own visual fields, then the draw of evaluation episode
        ``init_index`` (None: a demonstration scene, never perturbed)."""
        if self._perturber is None:
            return
        if init_index is None:
            self._perturber.restore()
        else:
            self._perturber.apply(self.task.suite, self.task.task_id, init_index)

    @property
    def renders(self) -> int:
        return 0 if self._renderer is None else self._renderer.renders

    def get_state(self) -> np.ndarray:
        return np.asarray(self.sim.get_state().flatten(), dtype=np.float64)

    def set_state(self, state: np.ndarray) -> None:
        set_flat_state(self.sim.model._model, self.sim.data._data, state)

    def robot_state(self) -> np.ndarray:
        """(8,) float32 proprio: eef pos (3), eef axis-angle (3), gripper finger qpos (2) — the OXE LIBERO state."""
        from robosuite.utils.transform_utils import convert_quat, quat2axisangle

        robot = self.raw.robots[0]
        eef = self.sim.data.site_xpos[robot.eef_site_id]
        # Same quantities as robosuite's robot0_eef_pos / robot0_eef_quat observables.
        quat = convert_quat(self.sim.data.get_body_xquat(robot.robot_model.eef_name), to="xyzw")
        grip = self.sim.data.qpos[robot._ref_gripper_joint_pos_indexes]
        return np.concatenate([eef, quat2axisangle(quat), grip]).astype(np.float32)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        with contextlib.suppress(Exception):
            self._env.close()
