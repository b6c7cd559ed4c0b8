"""Process-group set-up from torchrun's environment and the collectives training needs.

Under ``torchrun --nproc_per_node=N`` (env vars RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT)
:func:`init` starts NCCL on GPUs or gloo on CPU; without them everything runs as one process and
the collectives are identities, so the same training code serves a laptop and a cluster.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init(device: str | None = None) -> DistInfo:
    """Join the process group torchrun describes (once), or describe a single process.

    ``device``: "cpu", "cuda" or None (CUDA when available). With CUDA each rank takes the GPU of
    its LOCAL_RANK."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda:
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", rank=rank, world_size=world)
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    """(n, ...) local rows -> (W·n, ...) rows of all ranks in rank order, differentiable.

    The backward of ``torch.distributed.nn.all_gather`` sums every rank's gradient into the owner's
    rows, so a loss computed identically on all ranks over the global batch, followed by DDP's
    gradient averaging, gives exactly the single-process gradient (OpenCLIP's gather_with_grad)."""
    if not _active():
        return x
    return _GatherRows.apply(x)


class _GatherRows(torch.autograd.Function):
    """all_gather forward; backward = sum of all ranks' gradients, sliced to this rank's rows.
    (all_reduce + slice works on every backend; gloo has no reduce_scatter.)"""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:   # type: ignore[override]
        ctx.n, ctx.rank = x.shape[0], dist.get_rank()
        out = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(out, x.contiguous())
        return torch.cat(out, dim=0)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        g = g.contiguous().clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g[ctx.rank * ctx.n:(ctx.rank + 1) * ctx.n]


def gather_nograd(x: torch.Tensor) -> torch.Tensor:
    """(n, ...) -> (W·n, ...) without gradient: labels and ids."""
    if not _active():
        return x
    out = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(out, x.contiguous())
    return torch.cat(out, dim=0)


def mean_over_ranks(x: torch.Tensor) -> torch.Tensor:
    """Mean of a (detached) tensor over ranks: per-rank loss values -> the global-batch value."""
    if not _active():
        return x
    y = x.detach().clone()
    dist.all_reduce(y, op=dist.ReduceOp.SUM)
    return y / dist.get_world_size()


def sum_over_ranks(x: torch.Tensor) -> torch.Tensor:
    if not _active():
        return x
    y = x.detach().clone()
    dist.all_reduce(y, op=dist.ReduceOp.SUM)
    return y


class _SumOverRanks(torch.autograd.Function):
    """all_reduce(SUM) forward and backward: the differentiable sum of per-rank statistics."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:   # type: ignore[override]
        y = x.contiguous().clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        g = g.contiguous().clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch (all ranks), on any
    backend: ``nn.SyncBatchNorm`` refuses CPU tensors, and the gloo runs (and their test against
    one process) need the same normalisation as one process over the global batch. The backward
    of the all_reduce sums every rank's gradient of the statistics, which with DDP's gradient
    averaging gives the single-process gradient (as :func:`gather_with_grad` does for rows).
    Eval mode, or a single process, is plain BatchNorm on the running statistics."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2D input (N, C, ...), got {x.dim()}D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and _active()):
            return super().forward(x)
        self._check_input_dim(x)
        c, dims = x.shape[1], [0, *range(2, x.dim())]
        shape = (1, c) + (1,) * (x.dim() - 2)
        # Two passes (mean, then squared deviations), not E[x²] - E[x]²: features with a large
        # shared component (what image_norm exists for) lose every digit to cancellation.
        tot = _SumOverRanks.apply(torch.cat([x.sum(dims), x.new_full((1,), x.numel() / c)]))
        n = tot[-1]
        mean = tot[:c] / n
        centred = x - mean.view(shape)
        var = _SumOverRanks.apply((centred * centred).sum(dims)) / n
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(m * mean.detach())
                self.running_var.mul_(1 - m).add_(m * var.detach() * n / (n - 1).clamp_min(1.0))
        y = centred * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def sync_batchnorm(module: nn.Module) -> nn.Module:
    """Make every BatchNorm of ``module`` a :class:`GlobalBatchNorm`, in place (same parameters
    and buffers, so an optimizer built before keeps working). Call it before wrapping in DDP."""
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and not isinstance(m, nn.SyncBatchNorm):
            m.__class__ = GlobalBatchNorm
    return module


def barrier() -> None:
    if _active():
        dist.barrier()
