"""Per-variant loss assembly, as ``nn.Module``s so that DDP wraps model and loss parameters at once.

Pretraining variants (``PretrainConfig.variant``):

* ``lada``    L_total = w_CL·(L_a + λ·L_m) + w_IL·L_IL, soft targets S, adaptive MA weights
* ``no_scl``  the same with hard targets (1 only where all three primitives match)
* ``no_aw``   soft targets, fixed weights ``fixed_weights`` (0.5 / 0.5)
* ``clip_rt`` the CLIP-RT* objective (multi-positive sigmoid BCE of the context against the
  vocabulary's motion phrases, one positive per group; no-op frames weigh nothing)

``forward`` returns the unweighted terms (and ``H_S``, the mean entropy of the row-normalised
targets: the floor of L_a and L_m, detached, logged beside them); the weights depend on moving averages over the global
batch, which :class:`LossWeighting` keeps outside autograd. Contrastive terms are computed over
the global batch: embeddings are all-gathered with gradients and every rank evaluates the same
(N, N) loss, which with DDP's gradient averaging reproduces the single-process gradient exactly.
Parameters a variant never uses are frozen (DDP requires every trainable parameter to get a
gradient, and the "gradients reach every trainable parameter" test checks it). What differs between
variants (targets, weighting, embedding, prompt, frozen parameters) is read from
:mod:`lada.variants`, never decided by comparing names here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn as nn

from lada.losses import at_least_fp32
from lada.train import distributed as D
from lada.variants import get_family, get_variant

PRIMITIVES = ("translation", "rotation", "gripper")


def _freeze(module: nn.Module, prefixes: tuple[str, ...]) -> None:
    for name, p in module.named_parameters():
        if name.startswith(prefixes):
            p.requires_grad_(False)


class PretrainObjective(nn.Module):
    """Wraps a LadaModel; ``forward(images uint8 (n,H,W,3), batch) -> dict of scalar terms``."""

    def __init__(self, model: nn.Module, cfg: Any) -> None:
        super().__init__()
        self.model, self.variant = model, cfg.variant
        self.variant_spec = get_variant(cfg.variant)
        self.family = self.variant_spec.family
        self.temperature, self.lam = float(cfg.temperature), float(cfg.lam)
        self.soft_weights = tuple(float(w) for w in cfg.soft_weights)
        if self.family.motion_classes:
            from lada.baselines.clip_rt import ClipRtObjective
            self.clip_rt = ClipRtObjective()
            self.vocabulary, self.phrases = None, []    # fitted to the training data: set_vocabulary
        _freeze(model, self.family.pretrain_frozen)

    def targets(self, t: torch.Tensor, r: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """(N,) primitive ids ×3 -> (N, N) contrastive targets: the variant's (soft S, or hard for no_scl)."""
        return self.variant_spec.targets(t, r, g, self.soft_weights)

    def embed(self, images: torch.Tensor, instructions: list[str]) -> torch.Tensor:
        """(n, H, W, 3) uint8, n strings -> (n, E): A for the LaDA variants, the CLIP-RT* context.

        Pretraining is the paper's action-representation stage (§3.3), learnt from (V_t, L_t): a
        model's other observation inputs (``ModelConfig.inputs``: wrist_image, state) are left
        out here, their heads stay frozen at zero (lada.variants) and fine-tuning trains them."""
        if tuple(getattr(getattr(self.model, "cfg", None), "inputs", ("image",))) != ("image",):
            return self.family.embed(self.model, images, instructions, inputs=("image",))
        return self.family.embed(self.model, images, instructions)

    def forward(self, images: torch.Tensor, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        from lada.losses import dual_path_contrastive, imitation_loss, target_entropy_rows
        dev = images.device
        A = self.embed(images, batch["instruction"])
        if self.family.motion_classes:
            return {"L_CL": _clip_rt_term(self, A, batch, dev)}
        ids = {n: batch[n].to(dev).long() for n in PRIMITIVES}
        g_ids = [D.gather_nograd(ids[n]) for n in PRIMITIVES]                   # (N,) each
        S = self.targets(*g_ids)                                                # (N, N)
        P = self.model.encode_descriptions(batch["description"])               # (n, E)
        A_all, P_all = D.gather_with_grad(A), D.gather_with_grad(P)             # (N, E)
        terms = dual_path_contrastive(A_all, P_all, S, self.temperature, self.lam)
        terms["L_IL"] = imitation_loss(self.model.primitive_logits(A), ids)
        terms["H_S"] = target_entropy_rows(S).mean().detach()                   # not a loss: the floor
        return terms


class LossWeighting:
    """(w_IL, w_CL) per step: AdaptiveWeights over the global-batch loss values, or fixed."""

    def __init__(self, cfg: Any) -> None:
        from lada.losses import AdaptiveWeights
        self.variant = cfg.variant
        self.variant_spec = get_variant(cfg.variant)
        self.fixed = tuple(float(w) for w in cfg.fixed_weights)
        self.aw = AdaptiveWeights(cfg.aw_window)

    def __call__(self, l_il: float, l_cl: float) -> tuple[float, float]:
        if self.variant_spec.family.motion_classes:        # CLIP-RT*: its own loss only
            return 0.0, 1.0
        if not self.variant_spec.adaptive_weights:
            return self.fixed
        return self.aw.update(l_il, l_cl)

    def state_dict(self) -> dict[str, Any]:
        return self.aw.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.aw.load_state_dict(state)


class FinetuneObjective(nn.Module):
    """L1 on normalised action chunks, masked, averaged over the global number of valid entries;
    or the CLIP-RT* objective on the chunk's first action (the baseline's fine-tuning)."""

    def __init__(self, model: nn.Module, objective: str) -> None:
        super().__init__()
        self.model, self.objective = model, objective
        self.family = get_family(objective)
        if self.family.motion_classes:
            from lada.baselines.clip_rt import ClipRtObjective
            self.clip_rt = ClipRtObjective()
            self.vocabulary, self.phrases = None, []    # fitted to the training data: set_vocabulary
        _freeze(model, self.family.finetune_frozen)

    def embed(self, images: torch.Tensor, instructions: list[str], **obs: Any) -> torch.Tensor:
        """``obs``: the batch's other observation inputs (:func:`obs_inputs`), for a family that reads them."""
        return self.family.embed(self.model, images, instructions, **obs)

    def forward(self, images: torch.Tensor, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        dev = images.device
        A = self.embed(images, batch["instruction"], **obs_inputs(batch, dev))
        if self.family.motion_classes:
            return {"L_CL": _clip_rt_term(self, A, batch, dev)}
        pred = at_least_fp32(self.model.predict_actions(A))                     # (n, K, 7)
        target = batch["target"].to(dev)                                       # (n, K, 7)
        mask = batch["mask"].to(dev).to(pred.dtype)[..., None].expand_as(pred)  # (n, K, 7)
        # sum / (global count / W): DDP's mean over ranks then equals the global masked mean
        count = D.sum_over_ranks(mask.sum()) / max(1, _world())
        return {"L1": ((pred - target).abs() * mask).sum() / count.clamp_min(1.0)}


def obs_inputs(batch: dict[str, Any], device: Any) -> dict[str, torch.Tensor]:
    """The batch's optional observation inputs as ``LadaModel.embed_obs`` keywords on ``device``:
    ``wrist`` (the wrist frames (n, S, S, 3) uint8 or their cached features (n, F)) and ``state``
    (n, D) standardised; empty for a batch of agentview frames only."""
    out = {}
    if "wrist_image" in batch:
        out["wrist"] = batch["wrist_image"].to(device)
    if "state" in batch:
        out["state"] = batch["state"].to(device)
    return out


def _world() -> int:
    import torch.distributed as dist
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def set_vocabulary(objective: nn.Module, vocabulary: Any) -> None:
    """Give a CLIP-RT* objective its vocabulary (``lada.baselines.clip_rt.Vocabulary``), fitted to
    the run's training data (``lada.train.clip_rt_vocab``) before its first step."""
    objective.vocabulary, objective.phrases = vocabulary, list(vocabulary.phrases)


def _clip_rt_term(objective: nn.Module, A: torch.Tensor, batch: dict[str, Any], dev: Any) -> torch.Tensor:
    """CLIP-RT*'s L_CL: the contexts (n, E) against the (P, E) phrase features, the batch's
    ``motion_class`` (n, 7) positives, no-op rows (``motion_keep`` False) left out."""
    if objective.vocabulary is None:
        raise RuntimeError("CLIP-RT* objective has no vocabulary: call set_vocabulary before training")
    class_text = objective.model.encode_descriptions(objective.phrases, trim=True)    # (P, E)
    return objective.clip_rt(A, class_text, batch["motion_class"].to(dev), batch["motion_keep"].to(dev))


def motion_class_targets(vocabulary: Any, actions: np.ndarray, prev_gripper: np.ndarray
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 7) canonical actions, (n,) previous gripper -> CLIP-RT*'s (n, 7) phrase ids (one per
    group) and (n,) bool rows it trains on (not OFT no-ops)."""
    from lada.train.clip_rt_vocab import motion_labels
    return motion_labels(vocabulary, actions, prev_gripper)
