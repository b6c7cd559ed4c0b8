"""Fine-tuning (``lada finetune``): the MLP action head on chunks of K actions with L1 (paper §3.4),
from a pretraining checkpoint or from scratch, or the CLIP-RT* objective for the baseline.

Targets are normalised by :class:`lada.train.normalize.ActionNormalizer` (method and statistics go
into the checkpoint). A model reading the robot state (``model.inputs``) gets it standardised by
:class:`lada.train.normalize.StateNormalizer`, its mean/std from the training split (the
checkpoint's ``state_stats``, applied again by the policy); the wrist frame is not augmented. Held-out metrics: ``l1`` (mean absolute error of the normalised chunk over
valid steps) against ``l1_mean_action`` (predicting the normalised training mean action for every
step). CLIP-RT* predicts one action per query: its L1 is over the chunk's first action only, and
its ``motion_groups`` metrics (per-group accuracy, the gripper command without the previous state, the
recall of closed/open frames and of the frames where it closes or opens:
:class:`lada.train.clip_rt_vocab.GroupTally`) count the frames it trains on (no OFT no-ops).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn

from lada.losses import at_least_fp32
from lada.train import checkpoint as C
from lada.train import distributed as D
from lada.train.augment import augment, center_crop
from lada.train.config import FinetuneConfig, diff_keys
from lada.train.data import BatchStream, _with_features, check_splits, collate, eval_batches, feature_cache, is_map_style
from lada.train.loop import Job, LogFn, run, seed_everything
from lada.model import OBS_HEAD_PREFIXES
from lada.train.normalize import ActionNormalizer, StateNormalizer, compute_state_stats, compute_stats, merge_stats, read_stats
from lada.train.objectives import FinetuneObjective, motion_class_targets, obs_inputs
from lada.variants import checkpoint_family

# the canonical action's dimensions (lada.actions): end-effector delta position, delta rotation, gripper
ACTION_DIMS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
# model keys a fine-tuning run may change relative to its pretraining checkpoint (pretraining
# reads the agentview frame and the instruction only, so the observation inputs may be added here)
_FINETUNE_MODEL_KEYS = ("chunk", "freeze", "pretrained", "inputs", "state_dim")
# the action head and its input normalisation are fine-tuning's own: never taken from pretraining;
# nor are the optional inputs' heads, which pretraining keeps frozen at their zero start
_HEAD_KEYS = ("action_head.", "action_norm.", *OBS_HEAD_PREFIXES)


def _collate(items: list[dict[str, Any]], norm: ActionNormalizer, motion: Any = None,
             state_norm: StateNormalizer | None = None) -> dict[str, Any]:
    """``motion``: CLIP-RT*'s vocabulary (its phrase ids and no-op flags are added), or None;
    ``state_norm``: standardises the items' ``state`` (n, D) where the model reads it."""
    batch = collate(items)
    batch["target"] = norm.normalize(batch["actions"].float())                  # (n, K, 7)
    if state_norm is not None:
        batch["state"] = state_norm.normalize(batch["state"].float())           # (n, D)
    if motion is not None:
        if "prev_gripper" not in batch:
            raise KeyError("CLIP-RT* fine-tuning needs 'prev_gripper' in the fine-tuning items")
        batch["motion_class"], batch["motion_keep"] = motion_class_targets(
            motion, batch["actions"][:, 0].numpy(), batch["prev_gripper"].numpy())
    return batch


def _stats_from_data(data: Any, limit: int = 20000) -> dict[str, list[float]]:
    """Action statistics of (up to ``limit`` items of) a dataset: the fallback for injected data."""
    if is_map_style(data):
        items = (data[i] for i in range(min(len(data), limit)))
    else:
        items = (it for _, it in zip(range(limit), data))
    rows = [it["actions"][it["mask"]].numpy() for it in items]
    return compute_stats(np.concatenate(rows))


def _state_stats_from_data(data: Any, limit: int = 20000) -> dict[str, list[float]]:
    """State statistics of (up to ``limit`` items of) a dataset: the fallback for injected data."""
    if hasattr(data, "state_stats"):
        return data.state_stats()
    if is_map_style(data):
        items = (data[i] for i in range(min(len(data), limit)))
    else:
        items = (it for _, it in zip(range(limit), data))
    rows = []
    for it in items:
        if "state" not in it:
            raise KeyError("the model reads the robot state (model.inputs) and a training item has no 'state'")
        rows.append(np.asarray(it["state"], dtype=np.float64))
    return compute_state_stats(np.stack(rows))


def load_pretrained(cfg: FinetuneConfig, path: str) -> tuple[Any, dict[str, Any]]:
    """The pretraining checkpoint's spec and weights; its model config must match ``cfg.model``
    except for the fine-tuning keys (chunk, freeze)."""
    from lada.primitives import PrimitiveSpec
    ck = C.load(path)
    if ck["kind"] != "pretrain":
        raise ValueError(f"{path} is a {ck['kind']} checkpoint; fine-tuning starts from a pretrain checkpoint")
    keys = diff_keys(ck["config"]["model"], cfg.model.to_dict(), ignore=_FINETUNE_MODEL_KEYS)
    if keys:
        raise ValueError(f"fine-tuning model config differs from the pretraining checkpoint {path} in: {', '.join(keys)}")
    return PrimitiveSpec.from_params(ck["primitive_spec"]), ck


def _instructions(sources: Mapping[str, str]) -> list[str]:
    """Every instruction of the frames directories (a uniform task_ratio applies to each)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from lada.data.frames import part_files
    found: set[str] = set()
    for d in sources.values():
        for f in part_files(d):
            found.update(pc.unique(pq.read_table(f, columns=["instruction"]).column("instruction")).to_pylist())
    return sorted(found)


def build_datasets(cfg: FinetuneConfig, image_size: int, info: D.DistInfo, features: Any = None,
                   inputs: tuple[str, ...] = ("image",)) -> tuple[Any, Any]:
    """(training, held-out) FinetuneDataset of ``cfg.sources``; ``inputs``: the observation
    inputs the objective reads (the model's: LaDA and CLIP-RT* read the same)."""
    if not cfg.sources:
        raise ValueError("fine-tuning needs data: give cfg.sources (name -> frames dir) or train_data")
    from lada.data.frames import FinetuneDataset
    common = dict(sources=dict(cfg.sources), image_size=image_size, chunk=cfg.model.chunk, seed=cfg.seed,
                  heldout_fraction=cfg.heldout_fraction, task_ratio=cfg.instruction_ratios(_instructions), rank=info.rank, world_size=info.world_size,
                  instructions=list(cfg.instructions) if cfg.instructions else None, features=features,
                  inputs=tuple(inputs), state_dim=cfg.model.state_dim)
    return FinetuneDataset(split="train", decode_cache_mb=cfg.decode_cache_mb, **common), FinetuneDataset(split="heldout", **common)


@torch.no_grad()
def evaluate(objective: FinetuneObjective, data: Any, cfg: FinetuneConfig, norm: ActionNormalizer,
             batch_size: int, state_norm: StateNormalizer | None = None) -> dict[str, Any]:
    was_training = objective.training
    objective.eval()
    dev = next(objective.parameters()).device
    fam = objective.family
    vocab = getattr(objective, "vocabulary", None)
    coll = functools.partial(_collate, norm=norm, motion=vocab, state_norm=state_norm)
    mean_norm = torch.as_tensor(norm.normalize(np.asarray(norm.stats["mean"], dtype=np.float32)))   # (7,)
    sums = torch.zeros(4, dtype=torch.float64)      # |err| model, |err| mean action, entries, gripper hits
    dims = torch.zeros(2, 7, dtype=torch.float64)   # the same two error sums per action dimension
    crop = cfg.augment.crop_scale if cfg.augment.enabled else 1.0
    class_text = objective.model.encode_descriptions(objective.phrases, trim=True) if fam.motion_classes else None
    if fam.motion_classes:
        from lada.train.clip_rt_vocab import GroupTally
        tally = GroupTally(vocab)
    for batch in eval_batches(data, batch_size, cfg.eval_batches, coll):
        A = at_least_fp32(objective.embed(center_crop(batch["image"], crop).to(dev), batch["instruction"],
                                          **obs_inputs(batch, dev)))
        target, mask = batch["target"], batch["mask"]
        if fam.motion_classes:
            cls = objective.clip_rt.predict(A, class_text, vocab)                  # (n, 7) phrase ids
            pred = torch.as_tensor(norm.normalize(vocab.decode(cls)))[:, None]    # absolute gripper: no state fed in
            target, mask = target[:, :1], mask[:, :1]
            tally.add(cls, batch["motion_class"].numpy(), batch["prev_gripper"].numpy(),
                      (batch["motion_keep"] & mask[:, 0]).numpy())
        else:
            pred = objective.model.predict_actions(A).float().cpu()
        m = mask[..., None].expand_as(target).double()
        err = torch.stack([(pred - target).abs() * m, (mean_norm - target).abs() * m])   # (2, n, K, 7)
        dims += err.flatten(1, 2).sum(1)
        sums[0:2] += err.sum((1, 2, 3))
        sums[2] += m.sum()
        sums[3] += (((pred[..., 6] > 0) == (target[..., 6] > 0)).double() * mask).sum()
    sums, dims = D.sum_over_ranks(sums), D.sum_over_ranks(dims)
    groups = tally.summary(D.sum_over_ranks(tally.counts)) if fam.motion_classes else None
    if sums[2] == 0:
        raise ValueError("held-out fine-tuning dataset is empty: no evaluation possible")
    objective.train(was_training)
    # per dimension: which of the 7 the model learned; l1_ratio is their error sums' ratio (the
    # gripper's mean-action error, ~1 of a normalised 2, weighs most in it)
    per_dim = {name: {"l1": float(d[0] * 7 / sums[2]), "l1_mean_action": float(d[1] * 7 / sums[2]),
                      "l1_ratio": float(d[0] / d[1].clamp_min(1e-12))} for name, d in zip(ACTION_DIMS, dims.T)}
    out = {"l1": float(sums[0] / sums[2]), "l1_mean_action": float(sums[1] / sums[2]),
           "l1_ratio": float(sums[0] / sums[1].clamp_min(1e-12)), "per_dim": per_dim,
           "gripper_accuracy": float(sums[3] * 7 / sums[2]), "entries": int(sums[2]),
           "chunk_positions": 1 if fam.motion_classes else cfg.model.chunk}
    if groups is not None:
        out["motion_groups"] = groups
    return out


def finetune(cfg: FinetuneConfig, out_dir: str | Path, log_fn: LogFn | None = None, resume: bool | str = False,
             train_data: Any = None, heldout_data: Any = None, action_stats: Mapping[str, Any] | None = None,
             device: str | None = None, inputs: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Run (or resume) fine-tuning; returns ``{"heldout": {"l1", "l1_mean_action", ...}, "train", ...}``.
    ``action_stats``: normalisation statistics (default: the sources' stats.json, or computed from
    ``train_data``). ``resume``: False, True or "auto" (lada.train.loop._resumable); ``inputs``: the
    fingerprint "auto" checks (default: lada.train.checkpoint.inputs_fingerprint of the sources and
    the pretrained checkpoint)."""
    from lada.model import LadaModel
    info = D.init(device)
    seed_everything(cfg.seed, cfg.deterministic)
    pre = None
    spec = cfg.spec()
    if cfg.pretrained:
        spec, pre = load_pretrained(cfg, cfg.pretrained)
    # weights come from the checkpoint, so OpenCLIP's own pretrained weights are not loaded twice
    # ("wheels" is kept: it names the towers' start weights, which the feature cache is checked
    # against; weights_follow stops them being loaded twice)
    model = LadaModel(dataclasses.replace(cfg.model, pretrained=None) if pre and cfg.model.pretrained != "wheels"
                      else cfg.model, spec,
                      weights_follow=pre is not None)
    if pre is not None:
        own = {k: v for k, v in pre["model"].items() if not k.startswith(_HEAD_KEYS)}
        missing, unexpected = model.load_state_dict(own, strict=False)
        missing = [k for k in missing if not k.startswith(_HEAD_KEYS)]
        if missing or unexpected:
            raise ValueError(f"{cfg.pretrained}: weights do not fit the model (missing {missing[:5]}, unexpected {unexpected[:5]})")
    objective = FinetuneObjective(model, cfg.objective).to(info.device)
    # CLIP-RT*'s learnt sigmoid scale and bias carry over from a CLIP-RT* pretraining
    if pre is not None and objective.family.motion_classes and checkpoint_family(pre) is objective.family:
        objective.clip_rt.load_state_dict({k[len("clip_rt."):]: v for k, v in pre["objective"].items()
                                           if k.startswith("clip_rt.")})
    # the observation inputs this run reads: the model's, for both families (lada.variants)
    reads = objective.family.inputs(cfg.model.inputs)
    if train_data is None:
        train_data, heldout_data = build_datasets(cfg, model.image_size, info, feature_cache(cfg, model), reads)
        check_splits(cfg, train_data, heldout_data, "finetune")
    if heldout_data is None:
        raise ValueError("finetune: heldout_data is required when train_data is given")
    vocab = None
    if objective.family.motion_classes:      # CLIP-RT*: its own vocabulary, fitted to this run's training split
        from lada.train.clip_rt_vocab import fit_training_vocabulary
        from lada.train.objectives import set_vocabulary
        vocab = fit_training_vocabulary(train_data, cfg.sources, cfg.heldout_fraction)
        set_vocabulary(objective, vocab)
    if action_stats is None:
        action_stats = (merge_stats(read_stats(p) for p in cfg.sources.values()) if cfg.sources
                        else _stats_from_data(train_data))
    norm = ActionNormalizer(action_stats, cfg.normalization)
    state_stats = _state_stats_from_data(train_data) if "state" in reads else None
    state_norm = StateNormalizer(state_stats) if state_stats is not None else None
    coll = functools.partial(_collate, norm=norm, motion=vocab, state_norm=state_norm)
    stream = BatchStream(train_data, cfg.batch_size, info.rank, info.world_size, cfg.seed, cfg.num_workers, coll)
    term = objective.family.finetune_term

    def forward(m: nn.Module, batch: dict, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return m(images, batch)

    def weigh(v: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
        return {term: 1.0}, {}

    local = cfg.batch_size // info.world_size
    payload = {"primitive_spec": spec.to_dict(), "action_stats": norm.stats, "normalization": norm.method,
               "objective_name": cfg.objective, "towers": model.tower_info(),
               "clip_rt_vocabulary": vocab.to_dict() if vocab is not None else None,
               "pretrained_from": {"path": str(cfg.pretrained), "step": int(pre["step"]),
                                   "variant": pre.get("variant")} if pre is not None else None}
    if state_norm is not None:                  # the policy standardises the robot state with these
        payload["state_stats"] = state_norm.stats
    job = Job(kind="finetune", cfg=cfg, module=objective, stream=stream, forward=forward, weigh=weigh,
              evaluate=lambda m: evaluate(m, heldout_data, cfg, norm, local, state_norm), payload=payload,
              augment=lambda x, g, rows: augment(x, cfg.augment, g, rows),
              inputs=dict(inputs) if inputs is not None else C.inputs_fingerprint(_with_features(cfg), cfg.pretrained))
    return run(job, out_dir, info, log_fn, resume)
