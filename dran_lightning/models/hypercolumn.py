"""Hypercolumns for sparse-to-dense re-ranking (spec 3).

Tap sets, all post-activation maps of one forward pass:

- ``"full"`` (2048 * width channels, the reference's "one-forward" variant, spec 3.1): the inputs of
  tv-layers 14, 17, 21 (relu3_2, pool3, relu4_2) and of head layers 1 and 5 (head pool, ReLU after
  head conv 2);
- ``"light"`` (1280 * width, spec 3.2): encoder.2 output, encoder.3 output and the head output.

Each tap is resized to the stride-4 size (that of the first tap) with bilinear
``align_corners=True``, concatenated in tap order and L2-normalised per pixel in float32. Unlike the
reference (spec 10.2) the norm is clamped at ``HYPERCOLUMN_EPS``, so an all-zero pixel gives zeros
instead of NaN; every other pixel is unchanged.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from .vgg import scaled_channels

HypercolumnKind = Literal["full", "light"]
HYPERCOLUMN_EPS = 1e-12
# (encoder block, local layer) whose input is tapped: tv 14 -> (2, 5), 17 -> (3, 1), 21 -> (3, 5).
FULL_ENCODER_TAPS = {2: (5,), 3: (1, 5)}
FULL_HEAD_TAPS = (1, 5)


def hypercolumn_channels(kind: HypercolumnKind, width: float = 1.0) -> int:
    """Channel count of a hypercolumn at channel multiplier ``width``."""
    c256, c512 = scaled_channels(256, width), scaled_channels(512, width)
    return 2 * c256 + 3 * c512 if kind == "full" else c256 + 2 * c512


def build_hypercolumn(taps: list[torch.Tensor]) -> torch.Tensor:
    """taps: maps (B, C_i, H_i, W_i), the first at stride 4 -> (B, sum C_i, H_0, W_0) float32.

    Each tap is resized straight into its slice of one preallocated tensor, which is then
    normalised in place when no gradient is needed (about a third of the naive peak memory).
    """
    batch, _, height, width = taps[0].shape
    channels = sum(t.shape[1] for t in taps)
    hypercolumn = taps[0].new_empty((batch, channels, height, width), dtype=torch.float32)
    start, square_sum = 0, 0.0
    for tap in taps:
        end = start + tap.shape[1]
        if tap.shape[-2:] == (height, width):
            value = tap.float()
        else:
            value = F.interpolate(
                tap.float(), size=(height, width), mode="bilinear", align_corners=True
            )
        hypercolumn[:, start:end] = value
        # per tap: a channel reduction of a (B, C, H, W) map is 2.4x faster this way than
        # norm(dim=1), without a full-size temporary
        square_sum = square_sum + value.square().sum(dim=1, keepdim=True)
        start = end
    norm = square_sum.sqrt().clamp_min(HYPERCOLUMN_EPS)
    if torch.is_grad_enabled() and hypercolumn.requires_grad:
        return hypercolumn / norm
    return hypercolumn.div_(norm)
