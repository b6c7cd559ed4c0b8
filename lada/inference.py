"""A frozen image trunk as one optimised TorchScript graph, for the places that only run it forward.

The feature cache (``lada features``) and every evaluation query (LaDA's once a chunk, CLIP-RT*'s
every control step) run the pretrained EfficientNet trunk in eval mode with fixed weights. Eager
PyTorch pays, for each of its ~100 small convolutions, a BatchNorm as a separate pass and the
dispatcher's per-op overhead. ``torch.jit.freeze`` folds every BatchNorm into its convolution and
inlines the weights as constants; ``torch.jit.optimize_for_inference`` then fuses the activations
and picks oneDNN's kernels. Measured at one thread on 128 px frames, side by side in one run
(``python benchmarks/inference.py``): 1.5-1.9x at batches 1, 4, 8 and 64 (19.9 against 12.2 ms
a frame at batch 1, 12.6 against 8.2 at batch 8). A batch of 64 costs twice a batch of 8 per
frame in either form (its activations leave the cache), so the feature stage batches 8.

The graph computes the same function up to float rounding (max |diff| ~2e-5 on features of
magnitude ~7). Everything that reads a trunk's output at inference goes through it, the cache
included, so a cached feature and the live one at evaluation come from the same graph. The
training-time live trunk (no cache, or a trunk that trains) stays eager: a frozen graph has no
parameters to train.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import nn

GRAPH = "torchscript-frozen"          # recorded in the feature cache's meta.json ("graph"; lada.data.features)


class FrozenTrunk(nn.Module):
    """An eval-only trunk: the frozen TorchScript graph of a timm network, with the attributes
    LadaModel reads of a trunk (``num_features``; ``training``, always False). No parameters."""

    def __init__(self, graph: torch.jit.ScriptModule, num_features: int | None) -> None:
        super().__init__()
        self.graph = graph
        if num_features is not None:
            self.num_features = int(num_features)
        self.eval()

    def train(self, mode: bool = True) -> "FrozenTrunk":
        if mode:
            raise RuntimeError("a FrozenTrunk (lada.inference) runs forward only: it cannot train")
        return super().train(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:          # (B, 3, S, S) -> the trunk's output
        return self.graph(x)


def can_optimize(model: Any) -> bool:
    """Whether ``model``'s image trunk is a frozen timm network on the CPU that :func:`trunk_graph`
    can compile (a tower-less model, a trainable trunk or a CUDA model keeps its eager trunk)."""
    if getattr(model, "towers", None) is None or "image" not in model.frozen_trunks():
        return False
    trunk = model.clip.visual.trunk
    if isinstance(trunk, FrozenTrunk):
        return False
    return all(p.device.type == "cpu" for p in trunk.parameters())


def trunk_graph(model: Any) -> FrozenTrunk | None:
    """The frozen, optimised graph of ``model``'s image trunk (None where :func:`can_optimize` says
    no), traced at the model's image size; it accepts any batch size. ``model`` is not changed."""
    if not can_optimize(model):
        return None
    trunk = model.clip.visual.trunk
    was = trunk.training
    trunk.eval()
    size = int(model.image_size)
    example = torch.zeros(1, 3, size, size)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # torch 2.14 marks the TorchScript API deprecated in favour of torch.compile, which needs
            # a C++ toolchain and ~a minute of compilation per process on this CPU
            warnings.simplefilter("ignore", FutureWarning)
            graph = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(trunk, example)))
            graph(example)             # the first call specialises the graph: pay it here, not in a rollout
    finally:
        trunk.train(was)
    return FrozenTrunk(graph, getattr(trunk, "num_features", None))


def optimize_trunk(model: Any) -> bool:
    """Replace ``model.clip.visual.trunk`` by :func:`trunk_graph`, in place; returns whether it did.
    For a model that only runs forward from here on (an evaluation policy): the trunk has no
    parameters left, so neither ``state_dict`` nor training sees it."""
    graph = trunk_graph(model)
    if graph is None:
        return False
    model.clip.visual.trunk = graph
    return True
