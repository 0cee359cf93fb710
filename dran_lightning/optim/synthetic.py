"""Synthetic feature-metric alignment problems with a known answer (for tests and benchmarks).

A query camera looks at random 3D points; its feature map is a smooth random field (a sum of
random low-frequency sinusoids per channel, L2-normalised per pixel) and the reference features
are that field sampled at the ground-truth projections, so the correspondences are exact and the
true pose is a zero-residual minimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry import Camera, Pose, sample_map
from .coarse_to_fine import LMLevel

__all__ = ["SyntheticProblem", "make_problem", "perturb", "pyramid", "reprojection_error"]


@dataclass(frozen=True)
class SyntheticProblem:
    """Inputs of :class:`FeatureMetricLM` plus the ground truth (B is the batch size).

    ``p3d`` (B, N, 3) world points, ``F_ref`` (B, N, C), ``W_ref`` (B, N), ``F_q`` (B, C, H, W),
    ``C_q`` (B, 1, H, W), ``camera`` (B,), ``q_from_world`` (B,) the ground truth.
    """

    p3d: torch.Tensor
    F_ref: torch.Tensor
    W_ref: torch.Tensor
    F_q: torch.Tensor
    C_q: torch.Tensor
    camera: Camera
    q_from_world: Pose


def _smooth_field(batch, channels, height, width, min_wavelength, generator, dtype):
    """Random sinusoid field (B, C, H, W), wavelengths in [min_wavelength, 4 min_wavelength]."""
    shape = (batch, channels, 1, 1)
    wavelength = min_wavelength * (1 + 3 * torch.rand(shape, generator=generator, dtype=dtype))
    angle = 2 * math.pi * torch.rand(shape, generator=generator, dtype=dtype)
    phase = 2 * math.pi * torch.rand(shape, generator=generator, dtype=dtype)
    y, x = torch.meshgrid(
        torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij"
    )
    k = 2 * math.pi / wavelength
    field = torch.sin(k * (torch.cos(angle) * x + torch.sin(angle) * y) + phase)
    return F.normalize(field, dim=1)


def make_problem(
    batch: int = 8,
    num_points: int = 256,
    channels: int = 16,
    height: int = 60,
    width: int = 80,
    depth: float = 5.0,
    min_wavelength: float | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> SyntheticProblem:
    """Random problems with points at depths ``depth * [0.8, 1.2]`` in the ground-truth view."""
    gen = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    params = torch.tensor([focal, focal, width / 2, height / 2], dtype=torch.float64)
    camera = Camera.from_model("PINHOLE", width, height, params.expand(batch, 4)).to(dtype)
    aa = torch.randn(batch, 3, generator=gen, dtype=dtype) * 0.5
    t = torch.randn(batch, 3, generator=gen, dtype=dtype)
    q_from_world = Pose.from_aa(aa, t)

    margin = 4.0
    uv = torch.rand(batch, num_points, 2, generator=gen, dtype=dtype)
    p2d = margin + uv * (camera.size.unsqueeze(1) - 1 - 2 * margin)
    z = depth * (0.8 + 0.4 * torch.rand(batch, num_points, generator=gen, dtype=dtype))
    p3d = q_from_world.inv().transform(camera.unproject(p2d, z))

    wavelength = min_wavelength if min_wavelength is not None else width / 2
    F_q = _smooth_field(batch, channels, height, width, wavelength, gen, dtype)
    C_q = torch.ones(batch, 1, height, width, dtype=dtype)
    return SyntheticProblem(
        p3d=p3d,
        F_ref=sample_map(F_q, p2d),
        W_ref=torch.ones(batch, num_points, dtype=dtype),
        F_q=F_q,
        C_q=C_q,
        camera=camera,
        q_from_world=q_from_world,
    )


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


def pyramid(problem: SyntheticProblem, strides: tuple[int, ...] = (1, 4, 16)) -> list[LMLevel]:
    """Per-level inputs (index = level), maps average-pooled by each stride and re-normalised,
    cameras ``camera.scale(1 / stride)``, reference features sampled at the true projections."""
    levels = []
    for stride in strides:
        F_q = F.normalize(F.avg_pool2d(problem.F_q, stride), dim=1) if stride > 1 else problem.F_q
        C_q = F.avg_pool2d(problem.C_q, stride) if stride > 1 else problem.C_q
        camera = problem.camera.scale(1 / stride)
        p2d, _ = camera.project(problem.q_from_world.transform(problem.p3d))
        levels.append(LMLevel(problem.p3d, sample_map(F_q, p2d), problem.W_ref, F_q, C_q, camera))
    return levels
