"""Contrastive pretraining (``lada pretrain``): the LaDA objective and its ablations, or CLIP-RT*.

Held-out evaluation: per-head primitive accuracy against the majority-class rate of the held-out
labels (the best constant predictor); per-head balanced accuracy (the mean of the per-class recalls
over the classes present) against its chance level 1/C_present, which is what any constant
predictor scores -- the measure that still says something where one class holds most samples
(the rotation head's "no rotation", ~75% of the default data, so 2x majority would exceed 1); and
action–primitive retrieval (top-1 of the sample's own description among the batch's distinct
descriptions) against always guessing the batch's most frequent description. CLIP-RT* has no
primitive heads: its primitive accuracy is that of the primitives of its decoded action, and its
per-group metrics (``motion_groups``: accuracy per group against the group's majority phrase, the
gripper command without the previous state, the recall of closed/open frames and of the frames
where the gripper closes or opens; :class:`lada.train.clip_rt_vocab.GroupTally`) are reported over
the frames it trains on (no OFT no-ops).

The learnable part of each contrastive loss (``contrastive.<loss>``, see
:func:`lada.losses.excess_summary`): on held-out batches of the training batch size, the loss,
its targets' entropy H (the floor), ``excess = L − H`` and the uniform prediction's excess
``ln N − H``. For L_a and L_m the targets are the variant's own (soft S, or hard for no_scl);
for CLIP-RT*'s sigmoid BCE (L_CL) H = 0 and the reference is the constant prediction at the
base rate 7/P (seven positives, one per group, of the vocabulary's P phrases; a binary entropy),
the best that knows nothing of the frame.

Observation inputs: pretraining is the paper's action-representation stage, learnt from (V_t, L_t):
it reads the agentview frame and the instruction only, whatever ``model.inputs`` names. The heads
of the other inputs (wrist frame, robot state) stay frozen at their zero start here and are
trained by fine-tuning (lada.train.objectives.PretrainObjective.embed, lada.variants).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn

from lada.losses import at_least_fp32, excess_summary, normalise_rows, soft_info_nce_rows, target_entropy_rows
from lada.train import checkpoint as C
from lada.train import distributed as D
from lada.train.augment import augment, center_crop
from lada.train.config import PretrainConfig
from lada.train.data import BatchStream, _with_features, check_splits, collate, eval_batches, feature_cache
from lada.train.loop import Job, LogFn, run, seed_everything
from lada.train.objectives import PRIMITIVES, LossWeighting, PretrainObjective, motion_class_targets
from lada.variants import get_variant


def _collate(items: list[dict[str, Any]], motion: Any = None) -> dict[str, Any]:
    """``motion``: CLIP-RT*'s vocabulary (its phrase ids and no-op flags are added), or None."""
    batch = collate(items)
    if motion is not None:   # CLIP-RT* labels of each sample (no-op test needs the previous gripper)
        batch["motion_class"], batch["motion_keep"] = motion_class_targets(
            motion, batch["action"].numpy(), batch["prev_gripper"].numpy())
    return batch


def build_datasets(cfg: PretrainConfig, image_size: int, info: D.DistInfo, features: Any = None) -> tuple[Any, Any]:
    """Train / held-out PretrainDatasets over ``cfg.sources`` (labelled frames directories)."""
    if not cfg.sources:
        raise ValueError("pretraining needs data: give cfg.sources (name -> labelled frames dir) or train_data")
    from lada.data.frames import PretrainDataset
    common = dict(sources=dict(cfg.sources), weights=dict(cfg.source_weights) or None, image_size=image_size,
                  seed=cfg.seed, shuffle_buffer=cfg.shuffle_buffer, heldout_fraction=cfg.heldout_fraction,
                  rank=info.rank, world_size=info.world_size, features=features)
    return PretrainDataset(split="train", decode_cache_mb=cfg.decode_cache_mb, **common), PretrainDataset(split="heldout", **common)


@torch.no_grad()
def evaluate(objective: PretrainObjective, data: Any, cfg: PretrainConfig, batch_size: int) -> dict[str, Any]:
    """Held-out metrics (see the module docstring); counts are summed over ranks."""
    model, spec = objective.model, objective.model.spec
    was_training = objective.training
    objective.eval()
    dev = next(objective.parameters()).device
    sizes = spec.sizes()
    hist = {n: torch.zeros(sizes[n], dtype=torch.float64) for n in PRIMITIVES}
    hits = {n: torch.zeros(sizes[n], dtype=torch.float64) for n in PRIMITIVES}     # per-class correct
    counts = torch.zeros(5, dtype=torch.float64)       # samples, retrieval hits, majority, (unused), heads' hits
    contrastive = torch.zeros(6, dtype=torch.float64)  # per-row sums (loss, entropy, ln N) of L_a, L_m
    reference = torch.zeros(1, dtype=torch.float64)    # per-row sum of the heads' reference loss
    crop = cfg.augment.crop_scale if cfg.augment.enabled else 1.0
    class_text, tally = None, None
    vocab = getattr(objective, "vocabulary", None)
    if objective.family.motion_classes:
        from lada.train.clip_rt_vocab import GroupTally
        class_text, tally = model.encode_descriptions(objective.phrases, trim=True), GroupTally(vocab)
    extra = tally.counts if tally is not None else torch.zeros(0, dtype=torch.float64)
    coll = functools.partial(_collate, motion=vocab)
    for batch in eval_batches(data, batch_size, cfg.eval_batches, coll):
        A = at_least_fp32(objective.embed(center_crop(batch["image"], crop).to(dev), batch["instruction"]))
        y = {n: batch[n].long() for n in PRIMITIVES}
        if class_text is None:
            logits = model.primitive_logits(A)
            pred = {n: v.argmax(1).cpu() for n, v in logits.items()}
            S = objective.targets(*(y[n].to(A.device) for n in PRIMITIVES))         # (n, n), for both sums
            contrastive += torch.tensor(_contrastive_sums(objective, A, batch, S))
            reference += _heads_reference_sum(objective, logits, S)
        else:
            from lada.primitives import decompose
            cls = objective.clip_rt.predict(A, class_text, vocab)                  # (n, 7) phrase ids
            p = decompose(vocab.decode(cls), spec)
            pred = {n: torch.from_numpy(np.asarray(getattr(p, n), dtype=np.int64)) for n in PRIMITIVES}
            keep = batch["motion_keep"]
            tally.add(cls, batch["motion_class"].numpy(), batch["prev_gripper"].numpy(), keep.numpy())
            contrastive[:3] += torch.tensor(_clip_rt_sums(objective, A, class_text, batch["motion_class"].to(dev),
                                                          keep.to(dev)))
        for n in PRIMITIVES:
            hist[n] += torch.bincount(y[n], minlength=sizes[n]).double()
            hits[n] += torch.bincount(y[n][pred[n] == y[n]], minlength=sizes[n]).double()
        uniq: dict[str, int] = {}
        own = torch.tensor([uniq.setdefault(d, len(uniq)) for d in batch["description"]])
        P = at_least_fp32(model.encode_text(model.tokenize(list(uniq))))
        sims = nn.functional.normalize(A, dim=-1) @ nn.functional.normalize(P, dim=-1).T
        counts[0] += len(own)
        counts[1] += (sims.argmax(1).cpu() == own).sum()
        counts[2] += torch.bincount(own).max()
        if class_text is None:
            counts[4] += (_heads_retrieval(logits, y, own) == own).sum()
    flat = torch.cat([counts, contrastive, reference, extra] + [hist[n] for n in PRIMITIVES]
                     + [hits[n] for n in PRIMITIVES])
    flat = D.sum_over_ranks(flat)
    end = 12 + len(extra)
    counts, contrastive, reference, extra = flat[:5], flat[5:11].tolist(), float(flat[11]), flat[12:end]
    parts = flat[end:].split([sizes[n] for n in PRIMITIVES] * 2)
    hist, hits = dict(zip(PRIMITIVES, parts[:len(PRIMITIVES)])), dict(zip(PRIMITIVES, parts[len(PRIMITIVES):]))
    present = {n: hist[n] > 0 for n in PRIMITIVES}
    total = float(counts[0])
    if total == 0:
        raise ValueError("held-out dataset is empty: no evaluation possible")
    out: dict[str, Any] = {
        "samples": int(total),
        "primitive_accuracy": {n: float(hits[n].sum()) / total for n in PRIMITIVES},
        "majority_accuracy": {n: float(hist[n].max()) / total for n in PRIMITIVES},
        "balanced_accuracy": {n: float((hits[n][present[n]] / hist[n][present[n]]).mean()) for n in PRIMITIVES},
        "balanced_chance": {n: 1.0 / int(present[n].sum()) for n in PRIMITIVES},
        "retrieval_accuracy": float(counts[1]) / total,
        "retrieval_majority": float(counts[2]) / total,
    }
    if class_text is not None:
        out["motion_groups"] = groups = tally.summary(extra)
        out["class_accuracy"] = groups["action_accuracy"]      # every group's phrase right
        out["contrastive"] = {"L_CL": excess_summary(*contrastive[:3], max(groups["frames"], 1))}
    else:
        out["retrieval_heads_reference"] = float(counts[4]) / total
        out["contrastive"] = {"L_a": excess_summary(*contrastive[:3], int(total)),
                              "L_m": excess_summary(*contrastive[3:], int(total)),
                              # both paths share the targets S, so one reference serves them
                              "heads_reference": excess_summary(reference, *contrastive[1:3], int(total))}
    objective.train(was_training)
    return out


def _contrastive_sums(objective: PretrainObjective, A: torch.Tensor, batch: dict[str, Any],
                      S: torch.Tensor) -> list[float]:
    """One held-out batch of a LaDA variant -> per-row sums (L_a, H, ln N, L_m, H, ln N) of its
    two contrastive paths against its own targets S (n, n) (soft S, or hard for no_scl)."""
    P = at_least_fp32(objective.model.encode_descriptions(batch["description"]))  # (n, E)
    H = float(target_entropy_rows(S).sum())
    log_n = len(A) * float(np.log(len(A)))
    l_a = float(soft_info_nce_rows(A, A, S, objective.temperature).sum())
    l_m = float(soft_info_nce_rows(A, P, S, objective.temperature).sum())
    return [l_a, H, log_n, l_m, H, log_n]


def _heads_retrieval(logits: dict[str, torch.Tensor], y: dict[str, torch.Tensor], own: torch.Tensor) -> torch.Tensor:
    """One held-out batch -> (n,) the description each frame's own primitive heads would retrieve:
    among the batch's U distinct descriptions (``own`` (n,) indexes them; a description names one
    (translation, rotation, gripper) triple), the one of highest joint log-probability
    ``Σ_head log p_head(its class)``. The retrieval top-1 within reach of what the embedding knows
    about an unseen frame's primitives, measured through the heads, as the heads' reference of the
    contrastive losses is for their excess."""
    # one frame of each description (any: frames of one description share their three classes)
    first = torch.zeros(int(own.max()) + 1, dtype=torch.long).scatter_(0, own, torch.arange(len(own)))
    score = sum(torch.log_softmax(at_least_fp32(logits[n]), dim=1).cpu()[:, y[n][first]] for n in PRIMITIVES)  # (n, U)
    return score.argmax(1)


def _heads_reference_sum(objective: PretrainObjective, logits: dict[str, torch.Tensor],
                         S: torch.Tensor) -> float:
    """One held-out batch -> the per-row sum of ``-Σ_j q_ij log q̂_ij``: the contrastive loss of a
    model whose similarities were exactly what its own primitive heads predict (q̂ = the rows of
    :func:`lada.soft_labels.expected_label_matrix`, normalised), against the true targets q (the rows of S).
    Its excess says how much of the learnable part is within reach of what the embedding knows
    about an unseen frame's primitives, measured through the heads."""
    from lada.soft_labels import expected_label_matrix
    probs = [torch.softmax(at_least_fp32(logits[n]), dim=1) for n in PRIMITIVES]
    weights = objective.soft_weights if objective.variant_spec.soft_labels else None
    q_hat = normalise_rows(expected_label_matrix(probs, weights))
    q = normalise_rows(S.to(q_hat.dtype))
    return float(-(q * torch.log(q_hat.clamp_min(1e-30))).sum())


def _clip_rt_sums(objective: PretrainObjective, A: torch.Tensor, class_text: torch.Tensor,
                  labels: torch.Tensor, keep: torch.Tensor) -> list[float]:
    """One held-out batch of CLIP-RT* -> sums over its kept rows (BCE, 0, base-rate BCE): its
    loss, the entropy of its binary targets, and the loss of the constant prediction q = G/P (the
    share of positives: one of each row's G groups) for every phrase."""
    c, g, m = class_text.shape[0], labels.shape[1], int(keep.sum())
    loss = float(objective.clip_rt(A, class_text, labels, keep)) * m            # the mean over m·P
    q = g / c
    base = -(q * np.log(q) + (1 - q) * np.log(1 - q))
    return [loss, 0.0, base * m]


def pretrain(cfg: PretrainConfig, out_dir: str | Path, log_fn: LogFn | None = None, resume: bool | str = False,
             train_data: Any = None, heldout_data: Any = None, device: str | None = None,
             inputs: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Run (or resume) pretraining; checkpoints under ``<out_dir>/checkpoints/``, the final weights
    in ``<out_dir>/model.pt``. Returns ``{"heldout": {...}, "train": {...}, "steps", "samples_per_s"}``.
    ``train_data``/``heldout_data``: datasets of pretraining items (default: built from cfg.sources).
    ``resume`` and ``inputs``: as :func:`lada.train.finetuning.finetune`."""
    from lada.model import LadaModel
    info = D.init(device)
    seed_everything(cfg.seed, cfg.deterministic)
    spec = cfg.spec()
    # a resumed run's weights come from its last.pt: OpenCLIP's random-init notice would be false
    model = LadaModel(cfg.model, spec, weights_follow=bool(resume) and C.last_path(out_dir).is_file())
    objective = get_variant(cfg.variant).objective(model, cfg).to(info.device)
    if train_data is None:
        train_data, heldout_data = build_datasets(cfg, model.image_size, info, feature_cache(cfg, model))
        check_splits(cfg, train_data, heldout_data, "pretrain")
    if heldout_data is None:
        raise ValueError("pretrain: heldout_data is required when train_data is given")
    family = objective.family
    vocab = None
    if family.motion_classes:        # CLIP-RT*: its vocabulary, fitted to the training split's actions
        from lada.train.clip_rt_vocab import fit_training_vocabulary
        from lada.train.objectives import set_vocabulary
        vocab = fit_training_vocabulary(train_data, cfg.sources, cfg.heldout_fraction)
        set_vocabulary(objective, vocab)
    stream = BatchStream(train_data, cfg.batch_size, info.rank, info.world_size, cfg.seed, cfg.num_workers,
                         functools.partial(_collate, motion=vocab))
    weighting = LossWeighting(cfg)

    def forward(m: nn.Module, batch: dict, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return m(images, batch)

    def weigh(v: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
        w_il, w_cl = weighting(v.get("L_IL", 0.0), v["L_CL"])
        weights = {"L_CL": w_cl} if family.motion_classes else {"L_CL": w_cl, "L_IL": w_il}
        logs = {"w_IL": w_il, "w_CL": w_cl}
        if "H_S" in v:               # the training batch's learnable part of each path (see evaluate)
            logs.update({"L_a_excess": v["L_a"] - v["H_S"], "L_m_excess": v["L_m"] - v["H_S"],
                         "excess_uniform": float(np.log(cfg.batch_size)) - v["H_S"]})
        return weights, logs

    local = cfg.batch_size // info.world_size
    job = Job(kind="pretrain", cfg=cfg, module=objective, stream=stream, forward=forward, weigh=weigh,
              evaluate=lambda m: evaluate(m, heldout_data, cfg, local),
              payload={"primitive_spec": spec.to_dict(), "action_stats": None, "variant": cfg.variant,
                       "towers": model.tower_info(),
                       "clip_rt_vocabulary": vocab.to_dict() if vocab is not None else None},
              augment=lambda x, g, rows: augment(x, cfg.augment, g, rows), extra=weighting,
              inputs=dict(inputs) if inputs is not None else C.inputs_fingerprint(_with_features(cfg)))
    return run(job, out_dir, info, log_fn, resume)
