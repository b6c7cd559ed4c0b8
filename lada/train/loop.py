"""The training engine shared by pretraining and fine-tuning.

One step: next batch -> seeded augmentation -> forward (bf16 autocast on CUDA) -> finite check of
every loss term -> backward -> global grad norm (clipped) and its finite check -> AdamW step ->
scheduler step -> ``log_fn``. Held-out evaluation every ``eval_every`` steps, ``last.pt`` every
``checkpoint_every`` steps and at the end. Both checks happen before the optimizer step, so a
non-finite run never corrupts its weights or checkpoints.

Determinism: augmentation draws from a generator seeded by (seed, step, rank) and the data cursor,
optimizer, scheduler and RNG states are checkpointed, so a resumed run computes the same steps as
an uninterrupted one. Every row given to ``log_fn`` is also kept in the checkpoint (``history``),
and a resumed run first replays the rows up to its checkpoint's step, so its curve (CSV, MLflow)
equals the uninterrupted run's: the rows a killed run logged after its last checkpoint are
recomputed, not duplicated.
"""

from __future__ import annotations

import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import torch.nn as nn

from lada.train import checkpoint as C
from lada.train import distributed as D

LogFn = Callable[[dict[str, float], int], None]


class NonFiniteError(FloatingPointError):
    """A loss term or gradient is NaN/inf; raised before the optimizer step."""


def seed_everything(seed: int, deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False


def configure_threads(threads: int) -> None:
    """This process's CPU threads: torch's intra-op pool, MKL/OpenMP and numpy's BLAS
    (threadpoolctl), and ``OMP/MKL/OPENBLAS_NUM_THREADS`` for the processes it starts (data loader
    workers). ``threads <= 0`` leaves everything as it is. Called at the start of :func:`run`,
    before the first training step (model construction does not depend on the thread count)."""
    if threads <= 0:
        return
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    torch.set_num_threads(threads)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(threads)          # BLAS libraries already loaded (numpy's OpenBLAS)
    except Exception:                       # threadpoolctl absent: torch's own pool is what counts
        pass


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine from 1 to ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def _can_fuse(params: list[nn.Parameter]) -> bool:
    return bool(params) and all(p.dtype in (torch.float32, torch.float16, torch.bfloat16)
                                and p.device.type in ("cpu", "cuda") for p in params)


def build_optimizer(module: nn.Module, optim: Any, total_steps: int) -> tuple[torch.optim.Optimizer, Any]:
    """AdamW over the trainable parameters (no weight decay on biases, norms, scalars, embeddings
    of shape (1,)-(D,)), with the warm-up + cosine LambdaLR."""
    decay, no_decay = [], []
    for _, p in module.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": optim.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}],
                            lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps,
                            # one fused kernel instead of a loop over tensors: on 2 CPU cores the
                            # step over the tiny model's ~8M parameters (6.3M of them the token
                            # embedding) falls from ~59 ms to ~11 ms, over half of a training step
                            fused=_can_fuse(decay + no_decay))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, optim.warmup_steps, total_steps, optim.min_lr_ratio))
    return opt, sched


def check_terms(terms: Mapping[str, float], step: int) -> None:
    for name, v in terms.items():
        if not math.isfinite(v):
            raise NonFiniteError(f"step {step}: non-finite loss term {name} = {v}; stopped before the optimizer step")


def check_grads(module: nn.Module, grad_norm: float, step: int) -> None:
    if math.isfinite(grad_norm):
        return
    bad = [n for n, p in module.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    raise NonFiniteError(f"step {step}: non-finite gradient (global norm {grad_norm}) in "
                         f"{', '.join(bad[:5]) or 'an unnamed parameter'}{' ...' if len(bad) > 5 else ''}; "
                         f"stopped before the optimizer step")


def step_generator(seed: int, step: int) -> torch.Generator:
    """The augmentation generator of one step: the same on every rank (each takes its rows)."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


@dataclass
class Job:
    """What a run plugs into the engine."""

    kind: str                                        # "pretrain" | "finetune"
    cfg: Any                                         # PretrainConfig | FinetuneConfig
    module: nn.Module                                # objective module holding the model
    stream: Any                                      # BatchStream
    # (module or its DDP wrapper, batch, images uint8 on device, step) -> terms with grad
    forward: Callable[[nn.Module, dict, torch.Tensor], dict[str, torch.Tensor]]
    # (global-batch term values) -> (total-loss weights per term, extra logged floats)
    weigh: Callable[[dict[str, float]], tuple[dict[str, float], dict[str, float]]]
    evaluate: Callable[[nn.Module], dict[str, Any]]  # runs on every rank; returns nested metrics
    payload: dict[str, Any]                          # static checkpoint content (spec, stats, ...)
    augment: Callable[[torch.Tensor, torch.Generator, tuple[int, int]], torch.Tensor]   # (images, gen, rows)
    extra: Any = None                                # state_dict()/load_state_dict() (loss weighting)
    inputs: Mapping[str, str] | None = None          # C.inputs_fingerprint(): checked by resume="auto"


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float)):
            out[f"{prefix}{k}"] = float(v)
    return out


def _own_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """The objective's own parameters (the model's weights are stored once, under "model")."""
    return {k: v for k, v in module.state_dict().items() if not k.startswith("model.")}


def _resumable(job: Job, last: Path, resume: bool | str) -> dict[str, Any] | None:
    """The checkpoint to continue, or None to start from step 0.

    ``resume=True`` continues ``last`` and refuses (ValueError) one of another kind or config;
    ``"auto"`` (what ``dvc.yaml``'s training stages use) continues it only if it is an unfinished run
    of the same kind, config and inputs (code, data bytes, initial weights) and otherwise starts
    over, saying why: an interrupted ``dvc repro`` resumes, a changed stage or ``dvc repro -f``
    trains afresh."""
    if resume not in (False, True, "auto"):
        raise ValueError(f"resume must be False, True or 'auto', got {resume!r}")
    if not resume or not last.is_file():
        return None
    if resume is True:
        ck = C.load(last)
        C.check_config(ck, job.cfg.to_dict(), last, job.kind)
        return ck
    try:
        ck = C.load(last)
    except Exception as e:                               # a torn or foreign file: nothing to continue
        print(f"{last}: starting over, not resuming: unreadable ({type(e).__name__}: {e})", flush=True)
        return None
    why = C.why_not_resume(ck, job.cfg.to_dict(), job.inputs or {}, job.kind)
    if why is None and int(ck["step"]) >= job.cfg.steps:
        why = f"it is a finished run (step {int(ck['step'])} of {job.cfg.steps})"
    if why is not None:
        print(f"{last}: starting over, not resuming: {why}", flush=True)
        return None
    print(f"{last}: resuming at step {int(ck['step'])} of {job.cfg.steps}", flush=True)
    return ck


def run(job: Job, out_dir: str | Path, info: D.DistInfo, log_fn: LogFn | None = None,
        resume: bool | str = False) -> dict[str, Any]:
    cfg, module = job.cfg, job.module
    configure_threads(int(getattr(cfg, "threads", 0)))
    out_dir = Path(out_dir)
    opt, sched = build_optimizer(module, cfg.optim, cfg.steps)
    start = 0
    logged: dict[str, float]
    history: list[dict[str, Any]] = []                 # [{"step": n, "metrics": {...}}], what log_fn got
    last = C.last_path(out_dir)
    ck = _resumable(job, last, resume)
    if ck is not None:
        module.load_state_dict({**{f"model.{k}": v for k, v in ck["model"].items()}, **ck["objective"]})
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        job.stream.load_state_dict(ck["sampler"])
        if job.extra is not None and ck.get("extra") is not None:
            job.extra.load_state_dict(ck["extra"])
        C.set_rng_state(ck["rng"])
        start = int(ck["step"])
        logged = dict(ck.get("last_logged") or {})
        history = [h for h in ck.get("history") or [] if int(h["step"]) <= start]
        if info.is_main and log_fn is not None:
            for h in history:
                log_fn(dict(h["metrics"]), int(h["step"]))
    else:
        logged = {}
    wrapped: nn.Module = module
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP
        D.sync_batchnorm(module)          # BatchNorm statistics over the global batch, as one process
        wrapped = DDP(module, device_ids=[info.device.index] if info.device.type == "cuda" else None)
    params = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
    autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if cfg.bf16 and info.device.type == "cuda"
                else nullcontext())
    speeds: list[float] = []
    heldout: dict[str, Any] | None = None

    def emit(metrics: dict[str, float], step: int) -> None:
        # plain floats: the checkpoint stays loadable with torch.load(weights_only=True)
        history.append({"step": step, "metrics": {k: float(v) for k, v in metrics.items()}})
        if info.is_main and log_fn is not None:
            log_fn(dict(metrics), step)

    def save(step: int) -> None:
        if not info.is_main:
            return
        payload = dict(job.payload, kind=job.kind, config=cfg.to_dict(), code_version=C.code_version(),
                       step=step, model=module.model.state_dict(), objective=_own_state(module),
                       optimizer=opt.state_dict(), scheduler=sched.state_dict(), rng=C.rng_state(),
                       sampler=job.stream.state_dict(), last_logged=dict(logged), history=list(history),
                       inputs=dict(job.inputs or {}),
                       extra=job.extra.state_dict() if job.extra is not None else None)
        C.save(last, payload)
        if cfg.keep_periodic:
            C.save(C.periodic_path(out_dir, step), payload)

    # train mode once, and again after each held-out evaluation (which leaves eval mode): the call
    # walks every submodule of both towers, ~2.6 ms (python benchmarks/inference.py), which every
    # step once paid, a tenth of a fine-tuning step on cached features
    module.train()
    for step in range(start, cfg.steps):
        n = step + 1                                          # optimizer steps done after this one
        t0 = time.perf_counter()
        batch = next(job.stream)
        local = batch["image"].shape[0]
        images = job.augment(batch["image"], step_generator(cfg.seed, step),
                             (info.rank * local, cfg.batch_size)).to(info.device)
        with autocast:
            terms = job.forward(wrapped, batch, images)
        values = {k: float(D.mean_over_ranks(v.detach().float())) for k, v in terms.items()}
        check_terms(values, n)
        weights, extra_logs = job.weigh(values)
        total = sum(weights[k] * terms[k] for k in weights)
        opt.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_([p for _, p in params], clip))
        check_grads(module, grad_norm, n)
        lr = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
        dt = time.perf_counter() - t0
        speeds.append(cfg.batch_size / dt)
        logged = {**values, **extra_logs, "loss": float(D.mean_over_ranks(total.detach().float())),
                  "lr": lr, "grad_norm": grad_norm, "samples_per_s": cfg.batch_size / dt}
        emit(logged, n)
        if n % cfg.eval_every == 0 or n == cfg.steps:
            heldout = job.evaluate(module)
            emit(_flatten(heldout, "heldout."), n)
            module.train()
        if n % cfg.checkpoint_every == 0 or n == cfg.steps:
            save(n)
    if heldout is None:                                       # resumed a finished run
        heldout = job.evaluate(module)
    if info.is_main:
        final = dict(job.payload, kind=job.kind, config=cfg.to_dict(), code_version=C.code_version(),
                     step=cfg.steps, model=module.model.state_dict(), objective=_own_state(module),
                     inputs=dict(job.inputs or {}))
        C.save(out_dir / "model.pt", final)
    D.barrier()
    return {"heldout": heldout, "train": logged, "steps": cfg.steps,
            "samples_per_s": float(np.median(speeds)) if speeds else None}
