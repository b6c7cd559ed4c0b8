"""The spatial image head (``ModelConfig.image_pool: spatial``), in a module of its own so that
both the model (:mod:`lada.model`) and the optional inputs' heads (:mod:`lada.obs_inputs`, which
the model imports) can build one without an import cycle."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class SpatialProjection(nn.Module):
    """The image head of ``image_pool: spatial``: the trunk's last-block map (B, C, h, w), or its
    flattening (B, C*h*w) as the feature cache stores it, -> (B, E).

    A 1x1 convolution reduces the channels, and one Linear reads the reduced map cell by cell,
    so the embedding keeps *where* things are. A global average pool keeps only *what*: with it
    the frozen Lite0 trunk's policy went to a black bowl in none of 21 libero_spatial episodes
    (whose tasks differ only in which of two identical bowls) and solved 13/21 of libero_object's
    (different objects) (reports at 2ca64b5). robomimic's visuomotor policies keep the map for
    the same reason (a spatial softmax over ResNet features)."""

    def __init__(self, channels: int, grid: tuple[int, int], embed_dim: int, reduced: int = 64) -> None:
        super().__init__()
        self.channels, self.grid = channels, tuple(grid)
        self.reduce = nn.Conv2d(channels, reduced, kernel_size=1)
        self.proj = nn.Linear(reduced * self.grid[0] * self.grid[1], embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:                # (B, C, h, w) | (B, C*h*w) -> (B, E)
        if x.ndim == 2:
            x = x.view(x.shape[0], self.channels, *self.grid)
        if tuple(x.shape[1:]) != (self.channels, *self.grid):
            raise ValueError(f"SpatialProjection expects (B, {self.channels}, {self.grid[0]}, {self.grid[1]}) "
                             f"trunk maps, got {tuple(x.shape)}")
        return self.proj(F.gelu(self.reduce(x)).flatten(1))
