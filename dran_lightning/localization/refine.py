"""Coarse-to-fine feature-metric refinement of a query pose against cached keyframe features.

The reference (docs/reference.md §5.8) feeds world coordinates in float32 to the LM. Here the points
are expressed in the initial camera frame (in float64, then cast) and the LM refines
``q_from_init`` from the identity; the result is ``q_from_init @ init_from_world``. The left
retraction ``exp(delta) o T`` and the camera-frame Jacobians make the iterates the same as
optimizing ``q_from_world`` directly, without float32 cancellation on large world coordinates.
For the same reason a left perturbation of ``q_from_init`` is the same perturbation of
``q_from_world``, so the LM's covariance at the last level (``FeatureMetricLM.covariance``) is
the refined pose's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dran_lightning.geometry import Camera, Pose
from dran_lightning.optim import LMLevel, LMStatus, coarse_to_fine

from .database import Keyframe
from .features import STRIDES


@dataclass(frozen=True)
class Refinement:
    """Outcome of the coarse-to-fine refinement of one query pose.

    Attributes:
        pose: the refined world-to-query pose (float64), None when a level failed.
        message: why it failed ("" on success).
        levels: the levels run, coarse to fine; statuses: their :class:`LMStatus`.
        costs: per level run, the mean robust cost over its valid points at the pose it
            started from and at its final pose.
        num_points: the points given to the LM; num_valid: those valid at the final pose of
            the last level run.
        covariance: ``(6, 6)`` float64 covariance of ``pose`` from the last level's system at
            its final pose (:class:`~dran_lightning.optim.LMCovariance`: translation first,
            left perturbation of ``q_from_world``); None without a pose or where that system
            is singular.
    """

    pose: Pose | None
    message: str
    levels: tuple[int, ...]
    statuses: tuple[LMStatus, ...]
    costs: tuple[tuple[float, float], ...]
    num_points: int
    num_valid: int
    covariance: np.ndarray | None = None


def _lm_points(keyframe: Keyframe, subset: Callable[[int], np.ndarray] | None):
    """The keyframe's points the LM uses: those it may use (``Keyframe.lm_valid``) among the
    ``subset`` of them (light mode), as indices, or a slice when that is every point."""
    if subset is None and keyframe.lm_valid is None:
        return slice(None)
    n = len(keyframe.p3d)
    index = np.arange(n) if subset is None else subset(n)
    if keyframe.lm_valid is not None:
        index = index[keyframe.lm_valid.cpu().numpy()[index]]
    return torch.from_numpy(index).to(keyframe.p3d.device)


def _level_inputs(level, p3d, keyframes, picks, features, confidences, camera) -> LMLevel:
    """The LM inputs of one level: the picked points (in the initial camera frame, ``(1, N, 3)``)
    with the keyframes' cached samples, the query's maps and the camera at that level."""
    device, dtype = p3d.device, p3d.dtype
    return LMLevel(
        p3d=p3d,
        F_ref=torch.cat([kf.features[level][s] for kf, s in zip(keyframes, picks)])[None],
        W_ref=torch.cat([kf.confidences[level][s] for kf, s in zip(keyframes, picks)])[None],
        # channels-last (as bf16 compute gives them): the norm and grid_sample then read each
        # point's channels contiguously, several times faster on the CPU
        F_q=F.normalize(features[level][None].contiguous(memory_format=torch.channels_last), dim=1),
        C_q=confidences[level][None],
        camera=camera.scale(1.0 / STRIDES[level]).to(device, dtype).unsqueeze(0),
    )


@torch.no_grad()
def _covariance(optimizer, x: LMLevel, pose: Pose) -> np.ndarray | None:
    """The ``(6, 6)`` covariance of the LM's ``pose`` (B = 1) at level inputs ``x``, None when
    its system is singular."""
    system = optimizer.covariance(x, pose)
    if not bool(torch.isfinite(system.covariance).all()):
        return None
    return system.covariance[0].cpu().numpy()


def refine_pose(
    optimizers: torch.nn.ModuleList,
    keyframes: Sequence[Keyframe],
    features: Sequence[torch.Tensor],
    confidences: Sequence[torch.Tensor],
    camera: Camera,
    q_from_world_init: Pose,
    levels: Sequence[int] = (2, 1, 0),
    subset: Callable[[int], np.ndarray] | None = None,
) -> Refinement:
    """Refine one query pose with the observations of ``keyframes`` (concatenated).

    Args:
        optimizers: one ``FeatureMetricLM`` per level (index = level).
        keyframes: cached keyframes whose points and features are used.
        features: query maps per level, fine to coarse, ``(C_l, H_l, W_l)`` (not normalised).
        confidences: query confidence maps per level, ``(1, H_l, W_l)``.
        camera: the query camera at the network input resolution, unbatched.
        q_from_world_init: initial world-to-query pose, unbatched.
        levels: levels in execution order (coarse to fine).
        subset: optional ``n -> indices`` selecting points of each keyframe (light mode); of
            those, the LM uses the points a keyframe marks valid at every level
            (``Keyframe.lm_valid``, a database of the reference's point set).

    Returns:
        :class:`Refinement` (``pose`` None when a level failed).
    """
    device, dtype = features[0].device, features[0].dtype
    picks = [_lm_points(kf, subset) for kf in keyframes]
    p3d_world = torch.cat([kf.p3d[s] for kf, s in zip(keyframes, picks)]).to(device)
    init = q_from_world_init.to(device, torch.float64)
    p3d = init.transform(p3d_world).to(dtype)[None]
    inputs: list[LMLevel | None] = [None] * len(STRIDES)
    for level in levels:
        inputs[level] = _level_inputs(level, p3d, keyframes, picks, features, confidences, camera)
    identity = Pose.identity(1, device=device, dtype=dtype)
    results = coarse_to_fine(optimizers, inputs, identity, levels_to_run=tuple(levels))
    statuses = tuple(LMStatus(int(r.status[0])) for r in results)
    pose, message, covariance = None, "", None
    for level, result, status in zip(levels, results, statuses):
        if bool(result.failed[0]):
            message = f"refinement failed at level {level} ({status.name}, {p3d.shape[1]} points)"
            break
    else:
        pose = results[-1].pose[0].to(torch.float64) @ init
        covariance = _covariance(optimizers[levels[-1]], inputs[levels[-1]], results[-1].pose)
    return Refinement(
        pose=pose,
        message=message,
        levels=tuple(levels),
        statuses=statuses,
        costs=tuple((float(r.cost[0, 0]), float(r.cost[0, -1])) for r in results),
        num_points=int(p3d.shape[1]),
        num_valid=int(results[-1].num_valid[0]),
        covariance=covariance,
    )
