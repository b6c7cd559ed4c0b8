"""One evaluation episode: the policy-query loop, its record, and what identifies an episode's
configuration (policy identity + task + protocol) for the resumable evaluator (lada.sim.rollout).

A policy reads the agentview frame and the instruction, ``predict(image, instruction)``, unless its
``inputs`` attribute names more (lada.policy: ``("image", "wrist_image", "state")`` for a model
trained with them): then each query also passes ``wrist_image=`` (the wrist camera's frame, rendered
when the protocol's ``wrist`` is on) and ``state=`` (``env.robot_state()``, the units the
demonstrations recorded, lada.sim.demos)."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import random
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Callable, Generator

import numpy as np

from lada.hashing import file_sha256
from lada.sim.base import EvalProtocol, Policy, TaskSpec
from lada.sim.render import RenderConfig


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', type(obj).__qualname__)}"


def policy_identity(factory: Callable[[], Any]) -> str:
    """What names the policy a factory builds, for the resume key.

    ``factory.identity()`` when it has one (``lada.policy.PolicyFactory``: the checkpoint's sha256);
    a ``functools.partial`` names its function and arguments, an argument that is an existing file
    by its sha256 (``partial(load_policy, "model.pt")``); anything else by its class only."""
    ident = getattr(factory, "identity", None)
    if callable(ident):
        return str(ident())
    if isinstance(factory, functools.partial):
        parts = [_qualname(factory.func)]
        for k, v in [(None, a) for a in factory.args] + sorted(factory.keywords.items()):
            if isinstance(v, (str, os.PathLike)) and Path(v).is_file():
                v = f"sha256:{file_sha256(v)}"
            parts.append(f"{k}={v!r}" if k else repr(v))
        return "|".join(parts)
    return _qualname(type(factory))


# the EvalProtocol fields that decide how an env renders: its make_env options, and the key under
# which an evaluator keeps one env (lada.sim.pool) for as long as they stay the same
RENDER_FIELDS = ("image_size", "camera", "wrist", "reflections", "multisample", "meshes")


def protocol_env(task: TaskSpec, proto: EvalProtocol, **overrides: Any) -> Any:
    """The env of ``task`` rendering as ``proto`` says (``RENDER_FIELDS``; ``overrides`` replace
    some, e.g. ``wrist=False``), as the evaluator builds it: ``lada.sim.base.make_env``."""
    from lada.sim.base import make_env
    return make_env(task, **{**{k: getattr(proto, k) for k in RENDER_FIELDS}, **overrides})


def policy_inputs(policy: Any) -> tuple[str, ...]:
    """What a policy reads: its ``inputs`` (a tuple, or a method returning one), else ``("image",)``."""
    got = getattr(policy, "inputs", None)
    if got is None:
        return ("image",)
    return tuple(got() if callable(got) else got)


def factory_inputs(factory: Callable[[], Any]) -> tuple[str, ...]:
    """What the policy a factory builds reads, asked in the evaluator's process before any worker
    builds it: :func:`policy_inputs` of the factory (``lada.policy.PolicyFactory.inputs()``, a
    ConstantPolicy that is its own factory), or for a ``functools.partial`` its function's
    ``inputs_of(*args, **kwargs)`` (``partial(load_policy, "model.pt")``: the checkpoint's);
    ``("image",)`` when it says nothing or cannot tell (a factory that fails then fails in the
    worker, as it did, and is recorded there)."""
    try:
        if isinstance(factory, functools.partial) and hasattr(factory.func, "inputs_of"):
            return tuple(factory.func.inputs_of(*factory.args, **factory.keywords))
        return policy_inputs(factory)
    except Exception:
        return ("image",)


def episode_config(policy_id: str, task: TaskSpec, proto: EvalProtocol) -> str:
    """Hash of everything that defines an episode besides its (init, seed): policy, task, protocol."""
    extra = {k: v for k, v in sorted(task.extra.items()) if isinstance(v, (str, int, float, bool))}
    protocol = asdict(proto)
    if not protocol.get("perturb"):      # unperturbed: the key it had before perturbations existed
        protocol.pop("perturb", None)
    blob = json.dumps({"policy": policy_id, "task": [task.suite, task.task_id, task.name, task.instruction, extra],
                       "protocol": protocol}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class ConstantPolicy:
    """Returns the same chunk of K actions at every query: the evaluator's cost floor (benchmarks, tests)."""

    def __init__(self, action: tuple[float, ...] = (0, 0, 0, 0, 0, 0, -1), k: int = 8) -> None:
        self.chunk = np.tile(np.asarray(action, dtype=np.float64).reshape(1, 7), (k, 1))

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        return self.chunk

    def predict_batch(self, images: np.ndarray, instructions: list[str]) -> np.ndarray:
        return np.broadcast_to(self.chunk, (len(instructions),) + self.chunk.shape)

    def reset(self) -> None:
        """Stateless."""

    def identity(self) -> str:
        return f"ConstantPolicy:{hashlib.sha256(self.chunk.tobytes()).hexdigest()[:16]}"

    def __call__(self) -> "ConstantPolicy":      # a ConstantPolicy is its own picklable factory
        return self


def seed_everything(seed: int) -> None:
    # Per episode, so results do not depend on which worker ran which episode.
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def protocol_for(task: TaskSpec, protocol: EvalProtocol | dict | None) -> EvalProtocol:
    if protocol is None:
        return task.protocol
    if isinstance(protocol, EvalProtocol):
        return protocol
    return replace(task.protocol, **protocol)


def check_chunk(out: Any) -> np.ndarray:
    chunk = np.asarray(out, dtype=np.float64)
    if chunk.ndim == 1:
        chunk = chunk[None]
    if chunk.ndim != 2 or chunk.shape[1] != 7 or chunk.shape[0] == 0:
        raise ValueError(f"policy returned actions of shape {chunk.shape}, expected (K, 7)")
    if not np.all(np.isfinite(chunk)):
        raise ValueError("policy returned non-finite actions")
    return chunk


def make_record(task: TaskSpec, init_index: int, proto: EvalProtocol, success: bool, steps: int, seconds: float,
            reason: str, config: str = "") -> dict[str, Any]:
    return {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init_index": int(init_index),
            "seed": int(proto.seed), "success": bool(success), "steps": int(steps), "seconds": float(seconds),
            "failure_reason": "" if success else reason, "config": config}


WRIST_CAMERA = RenderConfig.wrist_camera          # the camera ``EvalProtocol.wrist`` adds to a render


def episode(env: Any, policy: Any, task: TaskSpec, init_index: int, proto: EvalProtocol,
            frames: list[np.ndarray] | None = None
            ) -> Generator[tuple[np.ndarray, dict[str, np.ndarray]], Any, dict[str, Any]]:
    """One episode as a generator: yields each query's ``(image, extras)``, is sent the policy's
    answer (a (K, 7) chunk, or the exception the query raised), returns the record
    (``StopIteration.value``). ``extras``: the other inputs the policy reads, as ``predict``
    keywords (``wrist_image`` (H, W, 3) uint8, ``state`` (8,) float32); {} for a policy that
    reads the agentview frame only (``inputs`` = ("image",)).

    Resets the policy (``policy.reset()``, where it has one) and seeds the RNGs at the start. Policy
    exceptions become the record's ``failure_reason``; env exceptions propagate. A policy reading
    an input the episode cannot give (no wrist camera in the protocol, an env without
    ``robot_state``) fails its episode with a policy error saying so."""
    seed_everything(proto.seed)
    inputs = policy_inputs(policy)
    t0 = time.perf_counter()
    steps, success, reason = 0, False, ""
    reset = getattr(policy, "reset", None)
    if callable(reset):
        try:
            reset()
        except Exception as e:
            reason = f"policy error: reset: {type(e).__name__}: {e}"
    env.reset(init_index)
    wait = np.asarray(proto.wait_action, dtype=np.float64)
    for _ in range(proto.num_wait_steps):
        env.step(wait)
    while not reason and steps < proto.max_steps and not success:
        extras: dict[str, np.ndarray] = {}
        if "state" in inputs:
            if not hasattr(env, "robot_state"):
                reason = f"policy error: ValueError: the policy reads state and {type(env).__name__} has no robot_state()"
                break
            # read before render(), which runs mj_forward: the demonstrations recorded it at the
            # same point of a step, right after env.step (lada.sim.demos.run_expert)
            extras["state"] = np.asarray(env.robot_state(), dtype=np.float32)
        views = env.render()
        image = views[proto.camera]
        if "wrist_image" in inputs:
            if WRIST_CAMERA not in views:
                reason = ("policy error: ValueError: the policy reads wrist_image and the protocol renders no "
                          "wrist camera (EvalProtocol.wrist is false)")
                break
            extras["wrist_image"] = views[WRIST_CAMERA]
        if frames is not None:
            frames.append(image)
        out = yield image, extras
        try:
            if isinstance(out, BaseException):
                raise out
            chunk = check_chunk(out)
        except Exception as e:  # a broken policy is a result, not a crash
            reason = f"policy error: {type(e).__name__}: {e}"
            break
        for a in chunk[: proto.action_chunk]:
            success = env.step(a)
            steps += 1
            if success or steps >= proto.max_steps:
                break
    if not success and not reason:
        reason = "timeout"
    return make_record(task, init_index, proto, success, steps, time.perf_counter() - t0, reason)


def query_policy(policy: Any, image: np.ndarray, instruction: str, extras: dict[str, Any] | None = None) -> Any:
    """``policy.predict(image, instruction, **extras)`` (the plain two-argument call when there are
    no extras), or the exception it raised."""
    try:
        return policy.predict(image, instruction, **extras) if extras else policy.predict(image, instruction)
    except Exception as e:
        return e


def run_episode(env: Any, policy: Policy, task: TaskSpec, init_index: int, proto: EvalProtocol,
                frames: list[np.ndarray] | None = None) -> dict[str, Any]:
    """One episode: reset (env and policy), wait steps, then query-render-execute K actions
    open-loop until done.

    Renders only at query steps (once per chunk). Policy exceptions become the record's
    ``failure_reason``; env exceptions propagate (the caller retries them once).
    """
    gen = episode(env, policy, task, init_index, proto, frames)
    try:
        image, extras = next(gen)
        while True:
            image, extras = gen.send(query_policy(policy, image, task.instruction, extras))
    except StopIteration as stop:
        return stop.value
