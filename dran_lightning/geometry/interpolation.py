"""Bilinear sampling of dense maps at sub-pixel points, with validity and spatial gradients.

Pixel (0, 0) is the centre of the top-left pixel. Sampling is ``grid_sample(bilinear,
align_corners=True, padding zeros)`` after Kornia's ``normalize_pixel_coordinates`` and a clamp of
the normalized grid to [-2, 2] (spec 5.2). A point is valid iff ``pad <= x <= W - 1 - pad`` and
``pad <= y <= H - 1 - pad``.

Spatial gradients follow PixLoc's convention, central differences over +-1 px, computed once per
map as ``kornia.filters.spatial_gradient(mode="diff", normalized=True)`` (replicate border) and
sampled bilinearly at the points. This equals PixLoc's central difference of bilinear samples
wherever ``pad >= 1`` (away from the border), and is a smooth, not piecewise-constant, derivative.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.filters import spatial_gradient
from kornia.geometry.conversions import normalize_pixel_coordinates

__all__ = ["interpolate", "map_gradients", "sample_map", "valid_points"]


def map_gradients(fmap: torch.Tensor) -> torch.Tensor:
    """Central-difference gradients of a map, (B, C, H, W) -> (B, C, 2, H, W) as (d/dx, d/dy)."""
    return spatial_gradient(fmap, mode="diff", order=1, normalized=True)


def sample_map(fmap: torch.Tensor, p2d: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``fmap`` (B, C, H, W) at pixels ``p2d`` (B, N, 2) -> (B, N, C)."""
    H, W = fmap.shape[-2:]
    grid = normalize_pixel_coordinates(p2d, H, W).clamp(-2, 2)
    values = F.grid_sample(
        fmap, grid.unsqueeze(1), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    return values.squeeze(2).transpose(1, 2)


def valid_points(p2d: torch.Tensor, height: int, width: int, pad: int) -> torch.Tensor:
    """Validity of pixels ``p2d`` (..., N, 2) in a ``height x width`` map with a border ``pad``."""
    x, y = p2d.unbind(-1)
    return (x >= pad) & (x <= width - 1 - pad) & (y >= pad) & (y <= height - 1 - pad)


def interpolate(
    fmap: torch.Tensor, p2d: torch.Tensor, pad: int = 1, return_gradients: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Sample a dense map at sub-pixel points.

    Args:
        fmap: dense map, (B, C, H, W).
        p2d: pixel coordinates (x, y), (B, N, 2).
        pad: border in pixels inside which points are invalid.
        return_gradients: also return the spatial gradients (see the module docstring).

    Returns:
        values (B, N, C), valid (B, N), and gradients (B, N, C, 2) as (d/dx, d/dy) or None.
    """
    if fmap.ndim != 4 or p2d.ndim != 3 or p2d.shape[-1] != 2 or p2d.shape[0] != fmap.shape[0]:
        raise ValueError(
            f"interpolate expects fmap (B, C, H, W) and p2d (B, N, 2) with the same B; "
            f"got {tuple(fmap.shape)} and {tuple(p2d.shape)}"
        )
    if pad < 0:
        raise ValueError(f"interpolate expects pad >= 0; got {pad}")
    C, H, W = fmap.shape[1:]
    p2d = p2d.to(fmap.dtype)
    valid = valid_points(p2d, H, W, pad)
    if not return_gradients:
        return sample_map(fmap, p2d), valid, None
    stacked = torch.cat([fmap, map_gradients(fmap).flatten(1, 2)], 1)
    sampled = sample_map(stacked, p2d)
    return sampled[..., :C], valid, sampled[..., C:].unflatten(-1, (C, 2))
