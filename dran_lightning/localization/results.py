"""Typed per-query results of the localization pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose

STATUSES = ("refined", "pnp_only", "retrieval_only", "failed")


@dataclass(frozen=True)
class QueryDetails:
    """Intermediate data of one query, for pictures and debugging (``return_details=True``).

    Attributes:
        image: ``(3, H, W)`` the network input; camera: its :class:`Camera`.
        features, confidences: the query maps per level (fine to coarse), batch dim dropped.
        keyframe: index of the winning (or top-1) keyframe; p2d ``(M, 2)`` its matches in the
            query, p3d ``(M, 3)`` their world points, inliers ``(M,)`` the PnP inlier mask.
    """

    image: torch.Tensor
    camera: Camera
    features: list[torch.Tensor]
    confidences: list[torch.Tensor]
    keyframe: int
    p2d: np.ndarray
    p3d: np.ndarray
    inliers: np.ndarray


@dataclass(frozen=True)
class QueryResult:
    """The outcome of one query.

    Attributes:
        name: the query name.
        status: "refined", "pnp_only", "retrieval_only" or "failed" (no pose at all).
        q_from_world: the world-to-camera pose (float64, CPU), None iff failed.
        num_inliers: PnP inliers of the winning candidate (0 without a PnP success).
        num_matches: ratio-test matches of the winning candidate.
        keyframe: the winning keyframe's name (the top-1 retrieval without PnP).
        retrieved: the top-K keyframe names.
        timings: seconds per stage (image, network, retrieval, matching, pnp, refinement, total).
        message: why a stage failed or fell back ("" when all went well).
        details: :class:`QueryDetails` when asked for.
    """

    name: str
    status: str
    q_from_world: Pose | None
    num_inliers: int = 0
    num_matches: int = 0
    keyframe: str | None = None
    retrieved: tuple[str, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    message: str = ""
    details: QueryDetails | None = None

    def to_record(self) -> dict:
        """Plain-data view (JSON-serialisable): name, status, qvec/tvec (wxyz, or None), counts,
        keyframe, retrieved, timings, message."""
        qvec = tvec = None
        if self.q_from_world is not None:
            q, t = self.q_from_world.to_colmap()
            qvec, tvec = q.tolist(), t.tolist()
        return {
            "name": self.name,
            "status": self.status,
            "qvec": qvec,
            "tvec": tvec,
            "num_inliers": self.num_inliers,
            "num_matches": self.num_matches,
            "keyframe": self.keyframe,
            "retrieved": list(self.retrieved),
            "timings": dict(self.timings),
            "message": self.message,
        }
