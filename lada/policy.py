"""Policies the evaluator calls, each rebuilt from one checkpoint file (``lada.sim.base.Policy``).

``LadaPolicy``: the fine-tuned action head, ``predict(image, instruction) -> (K, 7)`` actions in
environment units (robosuite OSC_POSE, gripper binarised to ±1) or canonical units, and
``predict_batch(images, instructions) -> (B, K, 7)``: B independent queries in one forward pass
(what the batched evaluator calls; a policy exposing it keeps no per-episode state).
``ClipRtPolicy``: the CLIP-RT* baseline: the best phrase of each group of its vocabulary (one per
arm axis, one for the gripper; the checkpoint's ``clip_rt_vocabulary``), summed into one action;
the gripper is opened or closed at every step. It records its last gripper command (``gripper``,
cleared by ``reset``); decoding never reads it.
Both apply the evaluation-time centre crop matching the training augmentation.

Observation inputs: a policy's ``inputs`` names what it reads besides the instruction, ``("image",)``
(the agentview frame) unless the LaDA model was trained with more (``ModelConfig.inputs``): then
``predict(image, instruction, wrist_image=..., state=...)`` needs the wrist camera's frame (H, W, 3)
uint8 (not cropped: training does not augment it) and/or the 8-D robot state in the units the
demonstrations recorded (lada.sim.scene_env.robot_state), standardised with the checkpoint's
``state_stats``. A missing input is a ValueError naming it. The evaluator reads ``policy.inputs``
(default ``("image",)``) to decide what to render and pass (lada.sim.episode).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lada.variants import checkpoint_family, trained_name

ACTION_SPACES = ("osc_pose", "canonical")


def _trained_for(ck: dict[str, Any], cls: type) -> bool:
    """Whether checkpoint ``ck`` was trained as a variant that ``cls`` serves (lada.variants)."""
    family = checkpoint_family(ck)
    return family is not None and issubclass(cls, family.policy_class())


def build_model(path: str | Path, device: str) -> tuple[Any, dict[str, Any], float]:
    """(LadaModel with the checkpoint's weights, the checkpoint dict, eval crop scale)."""
    from lada.model import LadaModel, ModelConfig
    from lada.primitives import PrimitiveSpec
    from lada.train import checkpoint as C
    ck = C.load(path, map_location=device)
    cfg = ck["config"]
    # nothing trains at inference: freeze only matters where it keeps pretrained trunks frozen, which
    # keeps them in eval mode and lets the text tower compute each instruction once (LadaModel.embed_texts)
    base = ModelConfig.from_params(dict(cfg["model"], pretrained=None))
    mcfg = dataclasses.replace(base, freeze="towers" if base.freeze == "towers" else "none")
    model = LadaModel(mcfg, PrimitiveSpec.from_params(ck["primitive_spec"]), weights_follow=True)
    model.load_state_dict(ck["model"])
    model.to(device).eval()
    # the frozen image trunk as the graph the feature cache was computed with (lada.inference):
    # 1.5-1.9x cheaper a frame (python benchmarks/inference.py)
    from lada.inference import optimize_trunk
    optimize_trunk(model)
    aug = cfg.get("augment", {})
    crop = float(aug.get("crop_scale", 1.0)) if aug.get("enabled", False) else 1.0
    return model, ck, crop


def _image_batch(image: np.ndarray, device: str, name: str = "image") -> torch.Tensor:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return torch.from_numpy(np.ascontiguousarray(img))[None].to(device)


def _image_stack(images: np.ndarray, n: int, device: str, name: str = "images") -> torch.Tensor:
    imgs = np.asarray(images)
    if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[-1] != 3 or imgs.shape[0] != n:
        raise ValueError(f"{name} must be uint8 (B, H, W, 3) with B = {n} instructions, got {imgs.dtype} {imgs.shape}")
    return torch.from_numpy(np.ascontiguousarray(imgs)).to(device)


def checkpoint_inputs(path: str | Path) -> tuple[str, ...]:
    """The observation inputs the policy of a checkpoint reads: its model's ``inputs`` (a
    checkpoint written before they existed: ``("image",)``), the image only for a family that
    reads no other. What the evaluator must render (lada.sim.episode.factory_inputs)."""
    from lada.model import ModelConfig
    from lada.train import checkpoint as C
    ck = C.load(path, mmap=True)          # the config only: the weights are not read
    family = checkpoint_family(ck)
    inputs = ModelConfig.from_params(dict(ck["config"]["model"], pretrained=None)).inputs
    return family.inputs(inputs) if family is not None else inputs


def _to_space(canonical: np.ndarray, space: str) -> np.ndarray:
    if space == "canonical":
        out = canonical.astype(np.float32).copy()
        out[..., 6] = (out[..., 6] > 0.5).astype(np.float32)
        return out
    from lada.actions import canonical_to_osc
    return canonical_to_osc(canonical)


def obs_keywords(policy: Any, n: int, wrist: Any, state: Any, single: bool) -> dict[str, torch.Tensor]:
    """The ``embed_obs`` keywords of n queries to ``policy`` (a LadaPolicy or ClipRtPolicy): the
    wrist frames (n, H, W, 3) uint8 and the standardised states (n, D), each only where the policy
    reads it (``policy.inputs``); a missing or malformed one is a ValueError naming it."""
    who = type(policy).__name__
    out: dict[str, torch.Tensor] = {}
    if "wrist_image" in policy.inputs:
        if wrist is None:
            raise ValueError(f"{who}: the model reads wrist_image (model.inputs) and none was given")
        out["wrist"] = (_image_batch(wrist, policy.device, "wrist_image") if single
                        else _image_stack(wrist, n, policy.device, "wrist_images"))
    if "state" in policy.inputs:
        if state is None:
            raise ValueError(f"{who}: the model reads state (model.inputs) and none was given")
        s = np.asarray(state, dtype=np.float32)
        s = s[None] if single else s
        d = policy.model.cfg.state_dim
        if s.shape != (n, d) or not np.isfinite(s).all():
            want = (d,) if single else (n, d)
            raise ValueError(f"state must be {want} finite numbers, got shape {np.asarray(state).shape}")
        out["state"] = torch.from_numpy(policy.state_normalizer.normalize(s)).to(policy.device)
    return out


def _state_normalizer(path: Any, ck: dict, model: Any) -> Any:
    """The checkpoint's robot-state standardisation, where its model reads the state; else None."""
    from lada.train.normalize import StateNormalizer
    if "state" not in model.cfg.inputs:
        return None
    if not ck.get("state_stats"):
        raise ValueError(f"{path}: the model reads state and the checkpoint has no 'state_stats'")
    return StateNormalizer(ck["state_stats"])


class LadaPolicy:
    """A fine-tuned LaDA model: (H, W, 3) uint8 image + instruction (+ the wrist frame and robot
    state where its model reads them, ``inputs``) -> (K, 7) actions."""

    def __init__(self, model: Any, normalizer: Any, crop_scale: float, action_space: str = "osc_pose",
                 device: str = "cpu", state_normalizer: Any = None) -> None:
        if action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {action_space!r}")
        self.model, self.normalizer, self.crop_scale = model, normalizer, crop_scale
        self.action_space, self.device = action_space, device
        self.chunk = model.cfg.chunk
        self.inputs: tuple[str, ...] = tuple(model.cfg.inputs)
        if "state" in self.inputs and state_normalizer is None:
            raise ValueError("LadaPolicy: the model reads state and no state_stats were given (state_normalizer)")
        self.state_normalizer = state_normalizer

    @classmethod
    def from_checkpoint(cls, path: str | Path, action_space: str = "osc_pose", device: str = "cpu") -> "LadaPolicy":
        from lada.train.normalize import ActionNormalizer
        model, ck, crop = build_model(path, device)
        if ck["kind"] != "finetune" or not _trained_for(ck, cls):
            raise ValueError(f"{path}: LadaPolicy needs an L1 fine-tuning checkpoint (kind {ck['kind']!r}, "
                             f"objective {ck.get('objective_name')!r}); CLIP-RT* checkpoints load with ClipRtPolicy")
        return cls(model, ActionNormalizer(ck["action_stats"], ck["normalization"]), crop, action_space, device,
                   state_normalizer=_state_normalizer(path, ck, model))

    @torch.no_grad()
    def predict(self, image: np.ndarray, instruction: str, wrist_image: np.ndarray | None = None,
                state: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8, str (, wrist (H', W', 3) uint8, state (D,)) -> (K, 7) float32 actions in
        ``action_space`` units. The wrist frame and state are read only where the model reads them."""
        from lada.train.augment import center_crop
        x = center_crop(_image_batch(image, self.device), self.crop_scale)
        m = self.model
        obs = obs_keywords(self, 1, wrist_image, state, single=True)
        A = m.embed_obs(x, [instruction], **obs) if obs else m.embed(x, [instruction])
        y = m.predict_actions(A)[0].float().cpu().numpy()                  # (K, 7) normalised
        return _to_space(self.normalizer.unnormalize(y), self.action_space)

    @torch.no_grad()
    def predict_batch(self, images: np.ndarray, instructions: list[str], wrist_images: np.ndarray | None = None,
                      states: np.ndarray | None = None) -> np.ndarray:
        """(B, H, W, 3) uint8, B instructions (, wrist (B, H', W', 3), states (B, D)) -> (B, K, 7)
        float32: :meth:`predict` of each row, in one forward pass (the model is in eval mode: rows
        do not interact)."""
        from lada.train.augment import center_crop
        instructions = list(instructions)
        x = center_crop(_image_stack(images, len(instructions), self.device), self.crop_scale)
        m = self.model
        obs = obs_keywords(self, len(instructions), wrist_images, states, single=False)
        A = m.embed_obs(x, list(instructions), **obs) if obs else m.embed(x, list(instructions))
        y = m.predict_actions(A).float().cpu().numpy()                     # (B, K, 7) normalised
        return _to_space(self.normalizer.unnormalize(y), self.action_space)

    def reset(self) -> None:
        """Nothing to clear: each query depends on its observation only."""


class ClipRtPolicy:
    """The CLIP-RT* baseline: one decoded motion per query, returned as ``(repeat, 7)``.

    Each query's action depends on its observation only (every group, the gripper's too, is
    decided from scratch); ``gripper`` records the last command, per episode. For E envs in
    lockstep, :meth:`fork` gives siblings that share the model, the phrase-feature matrix and the
    instruction cache but keep their own record, and :meth:`predict_siblings` answers several
    siblings' queries with one image-tower forward (the evaluator's ``lada.sim.pool.Runner`` does both).

    It reads what its model reads (``inputs``, the model's ``cfg.inputs``): the agentview frame, and
    the wrist frame and robot state where the model has them, as LaDA's policy does. CLIP-RT as
    published reads one agentview frame; a model with ``inputs: [image]`` is that."""

    TEXT_CACHE_SIZE = 4096                          # distinct instruction strings kept, then cleared

    def __init__(self, model: Any, crop_scale: float, action_space: str = "osc_pose", repeat: int = 1,
                 device: str = "cpu", *, vocabulary: Any, state_normalizer: Any = None) -> None:
        if action_space not in ACTION_SPACES or repeat < 1:
            raise ValueError(f"need action_space in {ACTION_SPACES} and repeat >= 1, got {action_space!r}, {repeat}")
        self.model, self.crop_scale, self.action_space, self.repeat, self.device = model, crop_scale, action_space, repeat, device
        self.inputs: tuple[str, ...] = tuple(model.cfg.inputs)
        if "state" in self.inputs and state_normalizer is None:
            raise ValueError("ClipRtPolicy: the model reads state and no state_stats were given (state_normalizer)")
        self.state_normalizer = state_normalizer
        self.vocabulary = vocabulary                # lada.baselines.clip_rt.Vocabulary: the training run's
        with torch.no_grad():                       # (P, E) phrase features, in the vocabulary's id order
            self.class_text = torch.nn.functional.normalize(
                model.encode_descriptions(list(vocabulary.phrases), trim=True).float(), dim=-1)
        # instruction -> (1, E) feature of its prompted text, shared with every fork (see _text)
        self.text_cache: dict[str, torch.Tensor] = {}
        self.family = object()      # shared with every fork: predict_siblings' check, the evaluator's group key
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, action_space: str = "osc_pose", repeat: int = 1,
                        device: str = "cpu") -> "ClipRtPolicy":
        from lada.baselines.clip_rt import Vocabulary
        model, ck, crop = build_model(path, device)
        if not _trained_for(ck, cls):
            raise ValueError(f"{path}: ClipRtPolicy needs a CLIP-RT* checkpoint (kind {ck['kind']!r}, "
                             f"objective {trained_name(ck)!r})")
        if not ck.get("clip_rt_vocabulary"):
            raise ValueError(f"{path}: a CLIP-RT* checkpoint without 'clip_rt_vocabulary' (written before "
                             f"the per-group vocabulary): train it again")
        return cls(model, crop, action_space, repeat, device, vocabulary=Vocabulary.from_dict(ck["clip_rt_vocabulary"]),
                   state_normalizer=_state_normalizer(path, ck, model))

    def reset(self) -> None:
        self.gripper = 0.0                          # canonical: episodes start open (a record only)

    def fork(self) -> "ClipRtPolicy":
        """A sibling for another env slot: the same model, class texts and instruction cache (no
        copy, no second model in memory), its own gripper, reset. Its queries may be answered
        together with this one's by :meth:`predict_siblings`."""
        import copy
        twin = copy.copy(self)                      # shallow: the shared objects stay shared
        twin.reset()
        return twin

    @torch.no_grad()
    def _text(self, instruction: str) -> torch.Tensor:
        """(1, E) text feature of ``prompted([instruction])``, computed once per instruction.

        An episode asks with one instruction at every step, and its text feature cost ~7 ms of a
        ~25 ms query at one thread. The feature is computed exactly as a query would (a batch of
        one, trimmed), so a cached query is bit-identical to an uncached one; the cache is valid
        while the weights do not change (an evaluation policy is built from a checkpoint, in eval
        mode, and never trained). Cleared in place past ``TEXT_CACHE_SIZE`` strings, so the forks
        sharing it keep sharing it."""
        feat = self.text_cache.get(instruction)
        if feat is None:
            from lada.baselines.clip_rt import prompted
            if len(self.text_cache) >= self.TEXT_CACHE_SIZE:
                self.text_cache.clear()
            m = self.model
            feat = self.text_cache[instruction] = m.embed_texts(prompted([instruction]), trim=True)
        return feat

    def classes(self, pixels: torch.Tensor, instructions: list[str],
                obs: dict[str, torch.Tensor] | None = None) -> np.ndarray:
        """(B, H, W, 3) uint8 tensor, B instructions, the other inputs' keywords (:func:`obs_keywords`)
        -> (B, 7) phrase ids, the best of each group: one image-tower forward (and one of the wrist
        frames), each row's text feature from the cache."""
        from lada.baselines.clip_rt import context
        from lada.obs_inputs import add_inputs
        from lada.train.augment import center_crop
        m = self.model
        v = m.encode_image(m.preprocess(center_crop(pixels, self.crop_scale)))   # (B, E)
        if self.inputs != ("image",):
            obs = obs or {}
            v = add_inputs(m, v, obs.get("wrist"), obs.get("state"), self.inputs)
        ctx = context(v, torch.cat([self._text(s) for s in instructions])).float()
        return self.vocabulary.best(torch.nn.functional.normalize(ctx, dim=-1) @ self.class_text.T)

    @torch.no_grad()
    def predict(self, image: np.ndarray, instruction: str, wrist_image: np.ndarray | None = None,
                state: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8, str (, wrist (H', W', 3) uint8, state (D,)) -> (repeat, 7) float32
        actions in ``action_space`` units. The wrist frame and state are read only where the model reads them."""
        obs = obs_keywords(self, 1, wrist_image, state, single=True)
        cls = self.classes(_image_batch(image, self.device), [instruction], obs)
        a = self.vocabulary.decode(cls)                                     # (1, 7) canonical
        self.gripper = float(a[0, 6])
        return _to_space(np.repeat(a, self.repeat, axis=0), self.action_space)

    @torch.no_grad()
    def predict_siblings(self, siblings: list["ClipRtPolicy"], images: np.ndarray, instructions: list[str],
                         wrist_images: np.ndarray | None = None, states: np.ndarray | None = None) -> np.ndarray:
        """B siblings (this policy's forks, this one included or not, each at most once), (B, H, W, 3)
        uint8, B instructions (, wrist (B, H', W', 3) uint8, states (B, D)) -> (B, repeat, 7) float32:
        row i is ``siblings[i].predict(images[i], instructions[i], ...)`` (up to the image tower's float rounding at batch B), in one image-tower
        forward (batch 4 costs ~2x batch 1, not 4x). Each row's gripper command is recorded in its
        own sibling; nothing is updated when the call raises, so the caller may then ask each row
        on its own."""
        siblings, instructions = list(siblings), list(instructions)
        if len(siblings) != len(instructions):
            raise ValueError(f"{len(siblings)} siblings for {len(instructions)} instructions")
        if len({id(p) for p in siblings}) != len(siblings):
            raise ValueError("a sibling appears twice: one episode asks once a step")
        if any(getattr(p, "family", None) is not self.family for p in siblings):
            raise ValueError("predict_siblings needs forks of this policy (or the policy it was forked from)")
        obs = obs_keywords(self, len(instructions), wrist_images, states, single=False)
        cls = self.classes(_image_stack(images, len(instructions), self.device), instructions, obs)
        a = self.vocabulary.decode(cls)                                     # (B, 7) canonical
        out = _to_space(np.repeat(a[:, None, :], self.repeat, axis=1), self.action_space)
        for p, g in zip(siblings, a[:, 6]):
            p.gripper = float(g)
        return out


def load_policy(path: str | Path, action_space: str = "osc_pose", device: str = "cpu") -> LadaPolicy | ClipRtPolicy:
    """The right policy class for a checkpoint: its variant's (lada.variants; LadaPolicy, whose
    check names what is wrong, for a checkpoint of no known variant)."""
    from lada.train import checkpoint as C
    family = checkpoint_family(C.load(path, mmap=True))   # which class: the config only
    cls = family.policy_class() if family is not None else LadaPolicy
    try:
        return cls.from_checkpoint(path, action_space, device=device)
    except (RuntimeError, KeyError, TypeError) as e:   # e.g. a state dict of another architecture
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise C.CheckpointError(f"{path}: cannot build a {cls.__name__} from it ({first})") from e


# the evaluator asks a ``functools.partial(load_policy, path)`` factory what its policy reads, to
# render the wrist camera for it (lada.sim.episode.factory_inputs)
load_policy.inputs_of = lambda path, *a, **k: checkpoint_inputs(path)   # type: ignore[attr-defined]


class PolicyFactory:
    """Picklable zero-argument factory for ``lada.sim.rollout.evaluate``: each worker process
    rebuilds the policy from the checkpoint file."""

    def __init__(self, path: str | Path, action_space: str = "osc_pose", device: str = "cpu") -> None:
        self.path, self.action_space, self.device = str(path), action_space, device

    def identity(self) -> str:
        """The evaluator's resume key for this policy: the checkpoint file's sha256 and the action
        space (the device does not change an episode's actions beyond float rounding)."""
        from lada.hashing import file_sha256
        return f"checkpoint sha256:{file_sha256(self.path)}|action_space={self.action_space}"

    def __call__(self) -> LadaPolicy | ClipRtPolicy:
        return load_policy(self.path, self.action_space, self.device)

    def inputs(self) -> tuple[str, ...]:
        """The observation inputs the policy reads (the evaluator renders the wrist camera for it)."""
        return checkpoint_inputs(self.path)


class ReplayPolicy:
    """Replays recorded env actions ``(T, 7)`` open-loop, ``k`` a query, from the start at every
    ``reset()``: a demonstration played back through the real evaluator (robomimic's playback),
    e.g. to check that actions survive the policy's normalisation round trip. Its own factory."""

    def __init__(self, actions: np.ndarray, k: int = 8) -> None:
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 7 or len(a) == 0:
            raise ValueError(f"ReplayPolicy needs actions of shape (T, 7), got {a.shape}")
        self.actions, self.k, self.t = a, int(k), 0

    def reset(self) -> None:
        self.t = 0

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        # past the recording: hold still with the gripper as last commanded
        chunk = self.actions[self.t:self.t + self.k]
        if len(chunk) < self.k:
            hold = np.concatenate([np.zeros(6), self.actions[-1, 6:]])
            chunk = np.concatenate([chunk, np.tile(hold, (self.k - len(chunk), 1))])
        self.t += self.k
        return chunk

    def identity(self) -> str:
        import hashlib
        return f"ReplayPolicy:{hashlib.sha256(self.actions.tobytes()).hexdigest()[:16]}:k={self.k}"

    def __call__(self) -> "ReplayPolicy":
        return self
