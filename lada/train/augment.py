"""OpenVLA's RLDS image augmentation, vectorised over a uint8 batch.

Order and ranges follow OpenVLA's ``image_aug`` defaults: random resized crop with area
``scale`` and aspect ratio 1 at a random position (resized back to the input size), then random
brightness (additive), contrast (about each image's per-channel mean), saturation and hue (in HSV),
clipping to [0, 1] after each step. All randomness comes from the ``generator`` passed in, so a
step's augmentation is a pure function of its seed (what makes resumed runs exact). The
evaluation-time counterpart is :func:`center_crop` (OpenVLA centre-crops at inference when
trained with crops).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from lada.train.config import AugmentConfig


def _uniform(rows: tuple[int, int, int], lo: float, hi: float, g: torch.Generator | None) -> torch.Tensor:
    """Draws for all ``total`` rows of the global batch, sliced to ``[start, start + n)``: every
    rank draws the same numbers, so W ranks augment exactly as one process would."""
    start, n, total = rows
    return (lo + (hi - lo) * torch.rand(total, generator=g))[start:start + n]


def _crop_resize(x: torch.Tensor, side: float, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) float; square crops of relative side ``side`` centred at (cx, cy) in [-1, 1]
    normalised coordinates, resampled to (H, W) with one batched grid_sample."""
    b = x.shape[0]
    theta = torch.zeros(b, 2, 3, dtype=x.dtype)
    theta[:, 0, 0] = side
    theta[:, 1, 1] = side
    theta[:, 0, 2] = cx
    theta[:, 1, 2] = cy
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1] -> HSV with hue in [0, 1)."""
    r, g, b = x.unbind(1)
    maxc, _ = x.max(1)
    minc, _ = x.min(1)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    d = delta.clamp_min(1e-12)
    h = torch.where(maxc == r, ((g - b) / d) % 6,
                    torch.where(maxc == g, (b - r) / d + 2, (r - g) / d + 4))
    h = torch.where(delta > 0, h / 6.0, torch.zeros_like(h)) % 1.0
    return torch.stack([h, s, maxc], 1)


def hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) HSV (hue in [0, 1)) -> RGB in [0, 1]."""
    h, s, v = x.unbind(1)
    k = torch.stack([(5 + h * 6) % 6, (3 + h * 6) % 6, (1 + h * 6) % 6], 1)   # R, G, B
    f = torch.clamp(torch.minimum(k, 4 - k), 0, 1)
    return v.unsqueeze(1) - (v * s).unsqueeze(1) * f


def augment(images: torch.Tensor, cfg: AugmentConfig, generator: torch.Generator | None = None,
            global_rows: tuple[int, int] | None = None) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> augmented uint8 (B, H, W, 3) (a copy; the input is untouched).

    ``global_rows = (start, total)``: these B images are rows ``start..start+B`` of a global batch
    of ``total`` (under DDP); the random parameters are those of a single process."""
    if not cfg.enabled:          # the identity for any batch, cached trunk features (B, F) included
        return images.clone()
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"augment expects uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}")
    b = images.shape[0]
    rows = (global_rows[0], b, global_rows[1]) if global_rows is not None else (0, b, b)
    x = images.permute(0, 3, 1, 2).float() / 255.0
    if cfg.crop_scale < 1:
        side = math.sqrt(cfg.crop_scale)           # area fraction, aspect ratio 1
        cx = _uniform(rows, side - 1, 1 - side, generator)
        cy = _uniform(rows, side - 1, 1 - side, generator)
        x = _crop_resize(x, side, cx, cy)
    view = (b, 1, 1, 1)
    if cfg.brightness > 0:
        x = (x + _uniform(rows, -cfg.brightness, cfg.brightness, generator).view(view)).clamp(0, 1)
    lo, hi = cfg.contrast
    if (lo, hi) != (1.0, 1.0):
        mean = x.mean(dim=(2, 3), keepdim=True)
        x = ((x - mean) * _uniform(rows, lo, hi, generator).view(view) + mean).clamp(0, 1)
    lo, hi = cfg.saturation
    if (lo, hi) != (1.0, 1.0) or cfg.hue > 0:
        hsv = rgb_to_hsv(x)
        sat = _uniform(rows, lo, hi, generator).view(b, 1, 1)
        dh = _uniform(rows, -cfg.hue, cfg.hue, generator).view(b, 1, 1)
        hsv = torch.stack([(hsv[:, 0] + dh) % 1.0, (hsv[:, 1] * sat).clamp(0, 1), hsv[:, 2]], 1)
        x = hsv_to_rgb(hsv).clamp(0, 1)
    return (x * 255.0).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def center_crop(images: torch.Tensor, crop_scale: float) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> uint8 (B, H, W, 3): the central square of area ``crop_scale``
    resized back, the deterministic counterpart of the training crop (identity at 1.0)."""
    if crop_scale >= 1:
        return images
    b = images.shape[0]
    x = images.permute(0, 3, 1, 2).float() / 255.0
    z = torch.zeros(b)
    x = _crop_resize(x, math.sqrt(crop_scale), z, z)
    return (x * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
