"""Typed per-query results of the localization pipeline."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose

if TYPE_CHECKING:
    from .confidence import Confidence
    from .refine import Refinement


class QueryStatus(str, Enum):
    """What a query's pose is (a ``str``: ``QueryStatus.REFINED == "refined"``).

    - ``refined``: the feature-metric refinement ran at every level and succeeded;
    - ``pnp_only``: the PnP pose of the best candidate (mode R+P, or a refinement that failed);
    - ``retrieval_only``: no candidate passed PnP and the refinement did not succeed either: the
      pose is the top-1 keyframe's (a coarse guess);
    - ``prior_only``: the caller's prior pose, returned unrefined (the refinement from it failed);
    - ``failed``: no pose at all (unreadable image, bad camera, an error in a stage).
    """

    REFINED = "refined"
    PNP_ONLY = "pnp_only"
    RETRIEVAL_ONLY = "retrieval_only"
    PRIOR_ONLY = "prior_only"
    FAILED = "failed"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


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
        status: a :class:`QueryStatus`.
        q_from_world: the world-to-camera pose (float64, CPU), None iff failed.
        q_from_world_init: the pose the refinement started from (the PnP pose, or the top-1
            keyframe's), None iff failed.
        num_inliers: PnP inliers of the winning candidate (0 without a PnP success).
        num_matches: ratio-test matches of the winning candidate.
        keyframe: the winning keyframe's name (the top-1 retrieval without PnP).
        retrieved: the top-K keyframe names in retrieval's order (a re-ranked shortlist first);
            retrieval_scores: their descriptor similarities.
        candidates: ``(keyframe name, PnP inliers)`` of every re-ranked candidate, in order.
        timings: seconds per stage (image, network, retrieval, matching, pnp, refinement, total).
        message: why a stage failed or fell back ("" when all went well).
        refinement: the LM's :class:`~dran_lightning.localization.refine.Refinement` (per-level
            statuses and costs, valid points), None when it did not run.
        covariance: ``(6, 6)`` float64 covariance of ``q_from_world`` in the tangent space of
            :meth:`Pose.retract` (translation first, left perturbation of ``q_from_world``): the
            LM's at its finest level when ``refined``, the PnP's when ``pnp_only``; None
            otherwise or where it is singular.
        confidence: the :class:`~dran_lightning.localization.confidence.Confidence` measures of
            the pose (None iff failed).
        reliable: whether the pose passes the ``ReliabilityRule``
            (:mod:`~dran_lightning.localization.confidence`); reliability: why not ("" when it
            does).
        details: :class:`QueryDetails` when asked for.
    """

    name: str
    status: QueryStatus
    q_from_world: Pose | None
    q_from_world_init: Pose | None = None
    num_inliers: int = 0
    num_matches: int = 0
    keyframe: str | None = None
    retrieved: tuple[str, ...] = ()
    retrieval_scores: tuple[float, ...] = ()
    candidates: tuple[tuple[str, int], ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    message: str = ""
    refinement: Refinement | None = None
    covariance: np.ndarray | None = None
    confidence: Confidence | None = None
    reliable: bool = False
    reliability: str = ""
    details: QueryDetails | None = None

    def __post_init__(self):
        object.__setattr__(self, "status", QueryStatus(self.status))

    @classmethod
    def failure(cls, name: str, message: str) -> QueryResult:
        """A query without a pose, with the reason."""
        return cls(name, QueryStatus.FAILED, None, message=message, reliability="failed")

    def to_record(self) -> dict:
        """Plain-data view (JSON-serialisable): name, status, qvec/tvec (wxyz, or None) and those
        of the initial pose, counts, keyframe, retrieved with scores, candidates with inliers,
        timings, message, the LM's levels, statuses, costs and valid points, the covariance (6
        rows), the confidence measures, reliable and why not."""
        qvec, tvec = _colmap(self.q_from_world)
        qvec_init, tvec_init = _colmap(self.q_from_world_init)
        lm = None
        if self.refinement is not None:
            r = self.refinement
            lm = {
                "levels": list(r.levels),
                "statuses": [s.name for s in r.statuses],
                "costs": [list(c) for c in r.costs],
                "num_points": r.num_points,
                "num_valid": r.num_valid,
            }
        return {
            "name": self.name,
            "status": self.status.value,
            "qvec": qvec,
            "tvec": tvec,
            "qvec_init": qvec_init,
            "tvec_init": tvec_init,
            "num_inliers": self.num_inliers,
            "num_matches": self.num_matches,
            "keyframe": self.keyframe,
            "retrieved": list(self.retrieved),
            "retrieval_scores": list(self.retrieval_scores),
            "candidates": [list(c) for c in self.candidates],
            "timings": dict(self.timings),
            "message": self.message,
            "lm": lm,
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "confidence": None if self.confidence is None else self.confidence.to_record(),
            "reliable": self.reliable,
            "reliability": self.reliability,
        }

    def colmap_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(qvec_wxyz, tvec)`` float64 arrays of the pose (for pose files), None iff failed."""
        if self.q_from_world is None:
            return None
        q, t = self.q_from_world.to_colmap()
        return q.numpy(), t.numpy()


def _colmap(pose: Pose | None) -> tuple[list[float] | None, list[float] | None]:
    if pose is None:
        return None, None
    q, t = pose.to_colmap()
    return q.tolist(), t.tolist()


def summarize(records: Iterable[QueryResult | Mapping]) -> str:
    """``localized k / n queries (refined a, pnp_only b, ...), reliable r`` plus one line per
    failure.

    Args:
        records: :class:`QueryResult` objects or their :meth:`QueryResult.to_record` dicts.
    """
    rows = [
        (r["name"], r["status"], r["message"], r.get("reliable", False))
        if isinstance(r, Mapping)
        else (r.name, r.status, r.message, r.reliable)
        for r in records
    ]
    counts = {s: sum(row[1] == s for row in rows) for s in QueryStatus}
    located = len(rows) - counts[QueryStatus.FAILED]
    by_status = ", ".join(f"{s} {counts[s]}" for s in QueryStatus)
    reliable = sum(row[3] for row in rows)
    lines = [f"localized {located} / {len(rows)} queries ({by_status}), reliable {reliable}"]
    lines += [f"  failed {name}: {msg}" for name, status, msg, _ in rows if status == "failed"]
    return "\n".join(lines)
