"""The verdict on one query: its stages' outcomes (:class:`Outcome`) as a :class:`QueryResult`.

The pose is the refined one when the refinement gave a pose that passes
``checks.refinement_problem`` against the :class:`~.stages.Evidence` of its start (status
``refined``), else the start's (``pnp_only``, ``retrieval_only`` or ``prior_only``) with the
reason in the message; its confidence and reliability follow (``confidence``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from dran_lightning.geometry import Pose

from .checks import refinement_problem
from .confidence import DEFAULT_RULE, Confidence, measure
from .database import MapDatabase
from .map_geometry import MapGeometry, median_depth
from .options import LocalizerOptions
from .refine import Refinement
from .rerank import Candidate, Reranking, pnp_threshold
from .results import QueryDetails, QueryResult, QueryStatus
from .stages import Evidence, PreparedQuery, QueryMaps, Retrieval


@dataclass(frozen=True)
class StageSeconds:
    """Seconds of the network (this query's share of its pass), the refinement, and the
    matching done for the check of an R+A pose (0 otherwise)."""

    network: float
    refinement: float
    matching: float = 0.0


@dataclass(frozen=True)
class Outcome:
    """What the stages gave for one query.

    Attributes:
        query, maps, retrieval: the prepared query, its network outputs and its retrieval.
        start: the pose the refinement started from (the winning PnP's, else the fallback
            start: the prior, or the top-1 keyframe's pose); status: the status a pose from
            that start has; message: why there is no PnP pose ("" when there is).
        refinement: the LM's outcome, None where it did not run.
        evidence: the matches the refined pose is checked against.
        rerank: the candidates' matches and PnP, None where none ran; winner: the candidate
            with most PnP inliers, None without a PnP success.
        keyframe: the winner's keyframe, else the first candidate, None without candidates.
        seconds: of the stages not in ``query``, ``retrieval`` and ``rerank``.
        details: attach :class:`QueryDetails` to the result.
    """

    query: PreparedQuery
    maps: QueryMaps
    retrieval: Retrieval
    start: Pose
    status: QueryStatus
    message: str
    refinement: Refinement | None
    evidence: Evidence
    rerank: Reranking | None
    winner: Candidate | None
    keyframe: int | None
    seconds: StageSeconds
    details: bool


def verdict(
    outcome: Outcome, options: LocalizerOptions, database: MapDatabase, geometry: MapGeometry
) -> QueryResult:
    """The :class:`QueryResult` of ``outcome``, for a map ``database`` of ``geometry``."""
    pose, status, message = _judged(outcome, options, geometry)
    covariance = None
    if status == QueryStatus.REFINED:
        covariance = outcome.refinement.covariance
    elif status == QueryStatus.PNP_ONLY:
        covariance = outcome.winner.pnp.covariance
    confidence = _confidence(outcome, database, pose, covariance)
    reliability = DEFAULT_RULE.problem(status, confidence)
    winner, rerank, keyframe = outcome.winner, outcome.rerank, outcome.keyframe
    return QueryResult(
        name=outcome.query.name,
        status=status,
        q_from_world=pose.to("cpu", torch.float64),
        q_from_world_init=outcome.start.to("cpu", torch.float64),
        num_inliers=winner.pnp.num_inliers if winner else 0,
        num_matches=winner.pnp.num_matches if winner else 0,
        keyframe=None if keyframe is None else database.names[keyframe],
        retrieved=tuple(database.names[i] for i in outcome.retrieval.keyframes),
        retrieval_scores=outcome.retrieval.scores,
        candidates=tuple(
            (database.names[c.keyframe], c.pnp.num_inliers)
            for c in (rerank.candidates if rerank else ())
        ),
        timings=timings(outcome),
        message=message,
        refinement=outcome.refinement,
        covariance=covariance,
        confidence=confidence,
        reliable=not reliability,
        reliability=reliability,
        details=_details(outcome) if outcome.details else None,
    )


def _judged(
    outcome: Outcome, options: LocalizerOptions, geometry: MapGeometry
) -> tuple[Pose, QueryStatus, str]:
    """The pose, status and message: the refined pose when it passes its checks, else the
    start's, with the reason the refinement failed or was rejected after the start's."""
    refinement, camera, evidence = outcome.refinement, outcome.query.camera, outcome.evidence
    pose, status, message = outcome.start, outcome.status, outcome.message
    if refinement is not None and refinement.pose is not None:
        problem = refinement_problem(
            refinement.pose, camera, geometry.centres, geometry.extent,
            pnp_threshold(options, camera), options.pnp_min_inliers,
            options.pnp_min_inlier_ratio, inliers=evidence.inliers, support=evidence.support,
            start=evidence.start,
            max_shift=(DEFAULT_RULE.max_shift_position, DEFAULT_RULE.max_shift_rotation),
        )  # fmt: skip
        if problem:
            message = "; ".join(m for m in (message, f"refinement rejected: {problem}") if m)
        else:
            pose, status = refinement.pose, QueryStatus.REFINED
    elif refinement is not None:
        message = "; ".join(m for m in (message, refinement.message) if m)
    return pose, status, message


def _confidence(
    outcome: Outcome, database: MapDatabase, pose: Pose, covariance: np.ndarray | None
) -> Confidence | None:
    """The :class:`Confidence` of the returned ``pose``, None without a keyframe."""
    if outcome.keyframe is None:
        return None
    winner, refinement = outcome.winner, outcome.refinement
    return measure(
        pose, outcome.query.camera, covariance,
        median_depth(database, [outcome.keyframe], pose),
        winner.pnp.q_from_world if winner else None,
        winner.pnp.covariance if winner else None, outcome.evidence.inliers,
        winner.pnp.num_matches if winner else 0,
        refinement.costs[-1][1] if refinement and refinement.costs else math.nan,
        unconfirmed=refinement is not None and winner is not None and pose is not refinement.pose,
    )  # fmt: skip


def timings(outcome: Outcome) -> dict[str, float]:
    """Seconds per stage of one query, and their ``total``."""
    rerank, seconds = outcome.rerank, outcome.seconds
    stages = {
        "image": outcome.query.seconds,
        "network": seconds.network,
        "retrieval": outcome.retrieval.seconds,
        "matching": (rerank.seconds_matching if rerank else 0.0) + seconds.matching,
        "pnp": rerank.seconds_pnp if rerank else 0.0,
        "refinement": seconds.refinement,
    }
    stages["total"] = sum(stages.values())
    return stages


def _details(outcome: Outcome) -> QueryDetails:
    """The winner's matches and inlier mask (empty without one) with the query's maps."""
    winner, query, maps = outcome.winner, outcome.query, outcome.maps
    if winner is None:
        p2d, p3d, inliers = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool)
    else:
        p2d, p3d, inliers = winner.p2d.numpy(), winner.p3d.numpy(), winner.pnp.inlier_mask
    return QueryDetails(
        query.image, query.camera, list(maps.features), list(maps.confidences), outcome.keyframe,
        p2d, p3d, inliers,
    )  # fmt: skip
