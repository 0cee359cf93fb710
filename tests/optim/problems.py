"""Synthetic feature-metric alignment problems with a known answer (for tests and benchmarks).

A query camera looks at random 3D points; its feature maps are a smooth random field (a sum of
random low-frequency sinusoids, one per channel, L2-normalised per pixel) evaluated at the pixel
centres of each pyramid level, and the reference features are the maps sampled at the
ground-truth projections, so the correspondences are exact and the true pose is a zero-residual
minimum at every level.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from dran_lightning.geometry import Camera, Pose, sample_map
from dran_lightning.optim import LMLevel

__all__ = ["SyntheticProblem", "make_levels", "make_problem", "perturb", "reprojection_error"]


@dataclass(frozen=True)
class SyntheticProblem(LMLevel):
    """A full-resolution :class:`LMLevel` (B is the batch size) plus the ground truth.

    ``p3d`` (B, N, 3) are world points and ``q_from_world`` (B,) the true query pose.
    """

    q_from_world: Pose = field(kw_only=True)


def _level_field(wave: torch.Tensor, camera: Camera, stride: int, channels: int) -> torch.Tensor:
    """The field (B, channels, h, w) at the pixel centres of a level of ``stride``.

    ``wave`` (B, C_max, 3) holds (wavenumber along x, along y, phase) in full-resolution pixels.
    """
    w, h = (int(v) for v in camera.size[0].tolist())
    y, x = torch.meshgrid(
        torch.arange(h, dtype=wave.dtype), torch.arange(w, dtype=wave.dtype), indexing="ij"
    )
    x_full, y_full = stride * x + (stride - 1) / 2, stride * y + (stride - 1) / 2
    kx, ky, phase = (v[..., None, None] for v in wave[:, :channels].unbind(-1))
    return F.normalize(torch.sin(kx * x_full + ky * y_full + phase), dim=1)


def make_levels(
    batch: int = 8,
    num_points: int = 256,
    channels: Sequence[int] = (16,),
    strides: Sequence[int] = (1,),
    height: int = 60,
    width: int = 80,
    depth: float = 5.0,
    min_wavelength: float | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> tuple[SyntheticProblem, list[LMLevel]]:
    """Random problems, one :class:`LMLevel` per stride (camera ``camera.scale(1 / stride)``).

    Points lie at depths ``depth * [0.8, 1.2]`` in the true view, inside the image; wavelengths are
    in ``[min_wavelength, 4 min_wavelength]`` full-resolution pixels (default ``width / 2``).

    Returns:
        the full-resolution problem (level 0's maps when ``strides[0] == 1``) and the levels.
    """
    if len(channels) != len(strides):
        raise ValueError(f"one channel count per stride; got {channels} and {strides}")
    gen = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    params = torch.tensor([focal, focal, width / 2, height / 2], dtype=torch.float64)
    camera = Camera.from_model("PINHOLE", width, height, params.expand(batch, 4)).to(dtype)
    aa = torch.randn(batch, 3, generator=gen, dtype=dtype) * 0.5
    q_from_world = Pose.from_aa(aa, torch.randn(batch, 3, generator=gen, dtype=dtype))

    margin = 4.0
    uv = torch.rand(batch, num_points, 2, generator=gen, dtype=dtype)
    p2d = margin + uv * (camera.size.unsqueeze(1) - 1 - 2 * margin)
    z = depth * (0.8 + 0.4 * torch.rand(batch, num_points, generator=gen, dtype=dtype))
    p3d = q_from_world.inv().transform(camera.unproject(p2d, z))

    shape = (batch, max(channels))
    wavelength = (min_wavelength or width / 2) * (1 + 3 * torch.rand(shape, generator=gen))
    angle = 2 * math.pi * torch.rand(shape, generator=gen)
    k = 2 * math.pi / wavelength
    phase = 2 * math.pi * torch.rand(shape, generator=gen)
    wave = torch.stack([k * torch.cos(angle), k * torch.sin(angle), phase], -1).to(dtype)

    W_ref = torch.ones(batch, num_points, dtype=dtype)
    levels = []
    for stride, dim in zip(strides, channels):
        level_camera = camera.scale(1 / stride) if stride != 1 else camera
        F_q = _level_field(wave, level_camera, stride, dim)
        C_q = torch.ones(batch, 1, *F_q.shape[-2:], dtype=dtype)
        p2d_level, _ = level_camera.project(q_from_world.transform(p3d))
        levels.append(LMLevel(p3d, sample_map(F_q, p2d_level), W_ref, F_q, C_q, level_camera))
    first = levels[0]
    problem = SyntheticProblem(
        p3d, first.F_ref, W_ref, first.F_q, first.C_q, camera, q_from_world=q_from_world
    )
    return problem, levels


def make_problem(
    batch: int = 8, num_points: int = 256, channels: int = 16, **kwargs
) -> SyntheticProblem:
    """A single full-resolution level; ``kwargs`` as in :func:`make_levels`."""
    return make_levels(batch, num_points, (channels,), (1,), **kwargs)[0]


def perturb(pose: Pose, max_deg: float, max_dist: float, seed: int = 0) -> Pose:
    """Left-perturb ``pose`` (B,) by rotations up to ``max_deg`` degrees about the camera centre
    and camera-centre shifts up to ``max_dist`` (uniform angle and length, random directions)."""
    gen = torch.Generator().manual_seed(seed)
    B = pose.shape[0]

    def random_vectors(max_norm):
        direction = F.normalize(torch.randn(B, 3, generator=gen, dtype=pose.dtype), dim=-1)
        return direction * max_norm * torch.rand(B, 1, generator=gen, dtype=pose.dtype)

    rotation = Pose.from_aa(random_vectors(math.radians(max_deg)), torch.zeros_like(pose.t))
    shift = Pose(torch.eye(3, dtype=pose.dtype).expand(B, 3, 3), random_vectors(max_dist))
    return shift @ rotation @ pose


def reprojection_error(problem: SyntheticProblem, pose: Pose) -> torch.Tensor:
    """Mean pixel distance between projections under ``pose`` and the ground truth, (B,)."""
    p2d_gt, valid = problem.camera.project(problem.q_from_world.transform(problem.p3d))
    p2d, _ = problem.camera.project(pose.transform(problem.p3d))
    error = torch.where(valid, (p2d - p2d_gt).norm(dim=-1), 0)
    return error.sum(-1) / valid.sum(-1).clamp(min=1)
