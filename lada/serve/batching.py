"""One served checkpoint: the policy of ``lada.policy`` run on a batch of requests at once.

``ServedPolicy.infer_batch(images, prompts, sessions, extras)`` computes what ``policy.predict``
computes for each request, in one forward pass per image shape (and wrist-frame shape, for a
policy that reads the wrist camera). A session is one connection's state:
CLIP-RT* records its last gripper command (``ClipRtPolicy.gripper``; its decoding never reads it),
so every connection keeps its own, starting open as ``ClipRtPolicy.reset`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from lada.hashing import file_sha256 as sha256_file


# a request's extra inputs -> the LadaPolicy.predict_batch keywords that take them stacked
_BATCH_KEYWORDS = {"wrist_image": "wrist_images", "state": "states"}


class Session:
    """One connection's policy state (CLIP-RT*: the gripper it last commanded, canonical 0 = open)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.gripper = 0.0


class ServedPolicy:
    """A ``LadaPolicy`` or ``ClipRtPolicy`` behind the server's micro-batcher."""

    def __init__(self, policy: Any) -> None:
        from lada.policy import ClipRtPolicy, LadaPolicy
        if not isinstance(policy, (LadaPolicy, ClipRtPolicy)):
            raise TypeError(f"can serve a LadaPolicy or ClipRtPolicy, got {type(policy).__name__}")
        self.policy = policy
        self.is_clip_rt = isinstance(policy, ClipRtPolicy)
        self.chunk = int(policy.repeat if self.is_clip_rt else policy.chunk)
        self.image_size = int(policy.model.image_size)
        from lada.sim.episode import policy_inputs
        self.inputs: tuple[str, ...] = policy_inputs(policy)       # what a request must carry
        self.state_dim = int(policy.model.cfg.state_dim)

    @torch.no_grad()
    def infer_batch(self, images: list[np.ndarray], prompts: list[str], sessions: list[Session],
                    extras: list[dict[str, np.ndarray]] | None = None) -> list[np.ndarray]:
        """B requests -> B (K, 7) float32 chunks, each equal to ``policy.predict`` on its own.
        ``extras``: each request's other inputs (``wrist_image`` (H, W, 3) uint8, ``state`` (D,)),
        for a policy that reads them (``inputs``)."""
        extras = extras if extras is not None else [{} for _ in images]
        out: list[np.ndarray | None] = [None] * len(images)
        groups: dict[tuple, list[int]] = {}
        for i, im in enumerate(images):
            shapes = tuple((n, np.shape(v)) for n, v in sorted(extras[i].items()))
            groups.setdefault((tuple(im.shape), shapes), []).append(i)
        for idx in groups.values():
            batch = np.stack([images[i] for i in idx])
            texts = [prompts[i] for i in idx]
            stacked = {_BATCH_KEYWORDS[n]: np.stack([extras[i][n] for i in idx]) for n in extras[idx[0]]}
            if self.is_clip_rt:
                chunks = self._clip_rt(batch, texts, [sessions[i] for i in idx], stacked)
            else:
                chunks = self._lada(batch, texts, stacked)
            for j, i in enumerate(idx):
                out[i] = np.ascontiguousarray(chunks[j], dtype=np.float32)
        return out  # type: ignore[return-value]

    def _pixels(self, batch: np.ndarray) -> torch.Tensor:
        from lada.train.augment import center_crop
        p = self.policy
        x = center_crop(torch.from_numpy(np.ascontiguousarray(batch)).to(p.device), p.crop_scale)
        return p.model.preprocess(x)

    def _lada(self, batch: np.ndarray, texts: list[str], extras: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """``extras``: the ``predict_batch`` keywords of the other inputs (``wrist_images``, ``states``)."""
        from lada.policy import _to_space
        p = self.policy
        if hasattr(p, "predict_batch"):                 # the policy's own batched path, where it has one
            return np.asarray(p.predict_batch(batch, texts, **(extras or {})), dtype=np.float32)
        m = p.model
        y = m.predict_actions(m.adapter(m.fuse(m.encode_image(self._pixels(batch)), m.embed_texts(list(texts))))).float().cpu().numpy()
        return _to_space(p.normalizer.unnormalize(y), p.action_space)

    def _clip_rt(self, batch: np.ndarray, texts: list[str], sessions: list[Session],
                 extras: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """``extras``: as :meth:`_lada`'s. The policy's own query path (``ClipRtPolicy.classes``),
        without its per-episode gripper record: each session keeps its own."""
        from lada.policy import _image_stack, _to_space, obs_keywords
        p = self.policy
        ex = extras or {}
        obs = obs_keywords(p, len(texts), ex.get("wrist_images"), ex.get("states"), single=False)
        cls = p.classes(_image_stack(batch, len(texts), p.device), list(texts), obs)   # (B, 7) phrase ids
        a = p.vocabulary.decode(cls)                                        # (B, 7) canonical
        for s, g in zip(sessions, a[:, 6]):
            s.gripper = float(g)
        return _to_space(np.repeat(a[:, None, :], p.repeat, axis=1), p.action_space)
