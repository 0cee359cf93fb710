"""Where the map's keyframes are: their camera centres and optical axes, the map's extent, the
median depth of their points in a pose, and the keyframes a prior pose picks as candidates."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose

from .checks import map_extent
from .database import MapDatabase

#: From a prior pose: keyframes searched (nearest first), the largest angle between their optical
#: axis and the prior's (degrees), the fewest map points they must show inside the query image
#: (the reference's ``min_points_opt``).
PRIOR_SEARCH_KEYFRAMES = 32
PRIOR_MAX_ANGLE = 45.0
MIN_PRIOR_POINTS = 10


def median_depth(database: MapDatabase, keyframes: Sequence[int], q_from_world: Pose) -> float:
    """Median depth of the keyframes' points in the frame of ``q_from_world``."""
    pose = q_from_world.to("cpu", torch.float64)
    points = torch.cat([database.keyframe_points(i) for i in keyframes])
    return float(pose.transform(points)[:, 2].median())


@dataclass(frozen=True)
class PriorCandidates:
    """The keyframes a prior pose picks (nearest first), and why there are none ("" when there
    are some)."""

    keyframes: tuple[int, ...]
    problem: str


@dataclass(frozen=True)
class MapGeometry:
    """The keyframes' camera centres ``(M, 3)`` and optical axes ``(M, 3)`` (z in world, CPU
    float64) and the map's extent (``checks.map_extent``)."""

    centres: torch.Tensor
    axes: torch.Tensor
    extent: float

    @classmethod
    def of(cls, database: MapDatabase) -> MapGeometry:
        """The geometry of ``database``'s keyframes; the scene depth of the extent is the median
        over a few keyframes (about 16) of their points' median depth."""
        centres = database.poses.inv().to("cpu", torch.float64).t
        axes = database.poses.R[..., 2, :].to("cpu", torch.float64)
        sample = range(0, len(database), max(1, len(database) // 16))
        depth = float(np.median([median_depth(database, [i], database.poses[i]) for i in sample]))
        return cls(centres, axes, map_extent(centres, depth))

    def prior_candidates(
        self, database: MapDatabase, prior: Pose, camera: Camera, count: int
    ) -> PriorCandidates:
        """The candidates of a prior pose: the nearest keyframes (by camera centre; ``count`` of
        them) that look the same way (optical axes within ``PRIOR_MAX_ANGLE``: the features are
        not viewpoint invariant) and see at least ``MIN_PRIOR_POINTS`` of their points inside
        the query image of ``camera`` from the prior."""
        prior = prior.to("cpu", torch.float64)
        distance = torch.linalg.vector_norm(self.centres - prior.inv().t, dim=-1)
        cosine = self.axes @ prior.R[2]
        observers, best = [], 0
        for index in torch.argsort(distance)[:PRIOR_SEARCH_KEYFRAMES].tolist():
            if cosine[index] < math.cos(math.radians(PRIOR_MAX_ANGLE)):
                continue
            _, visible = camera.project(prior.transform(database.keyframe_points(index)))
            visible_count = int(visible.sum())
            best = max(best, visible_count)
            if visible_count >= MIN_PRIOR_POINTS:
                observers.append(index)
            if len(observers) == count:
                break
        if not observers:
            return PriorCandidates((), (
                f"from the prior, no keyframe looking the same way sees {MIN_PRIOR_POINTS} map "
                f"points (at most {best})"
            ))  # fmt: skip
        return PriorCandidates(tuple(observers), "")
