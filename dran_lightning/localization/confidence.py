"""How far to trust a pose: its measured support and the ``reliable`` rule.

Every localized query gets a :class:`Confidence`, measured at the pose it returns:

- ``num_inliers``, ``inlier_ratio``: the winning PnP's RANSAC inliers and their share of its
  matches (0 without a PnP pose);
- ``reprojection``: the median distance, in pixels at a longer image side of 1024 (the scale of
  ``LocalizerOptions.pnp_max_error``), between those inliers' matches and the projections of their
  points with the returned pose: the agreement of the PnP evidence and the refinement;
- ``sigma_position``, ``sigma_rotation``: the 1-sigma size of the returned pose's covariance
  (the square root of the largest eigenvalue of its translation block, map units, and of its
  rotation block, degrees). The covariance is in the tangent space of :meth:`Pose.retract`
  (translation first, left perturbation of ``q_from_world``); a left rotation turns the camera
  about its centre, so the translation block, rotated by ``R^T``, is the covariance of the camera
  centre. ``pnp_sigma_position``, ``pnp_sigma_rotation``: the same of the PnP pose's covariance;
  the rule judges these: the PnP's covariance, scaled by its inliers' reprojection variance,
  predicts the spread of its poses (``tests/localization/test_pnp.py``), while the LM's, from
  features that are correlated between neighbouring pixels, is many times smaller than the
  errors it refines to;
- ``shift_position``, ``shift_rotation``: how far the returned pose is from the PnP pose it
  started from (camera centres, map units; angle, degrees);
- ``depth``: the median depth of the winning keyframe's points in the returned camera, the map's
  unit of length for the relative bounds below; ``cost``: the LM's final cost at the finest level;
- ``unconfirmed``: a PnP pose returned after the refinement from it ran and failed or was
  rejected: the dense features did not confirm it.

:class:`ReliabilityRule` turns them into the ``reliable`` flag. A pose is reliable when **all** of:

1. its status is ``refined`` or ``pnp_only`` (a pose from the sparse matches: never the top-1
   keyframe's pose or a prior returned unrefined);
2. the PnP has at least ``min_inliers`` inliers and ``min_inlier_ratio`` of its matches, and
   at least ``few_inliers_ratio`` of them when it has fewer than ``few_inliers`` inliers or
   when it is ``unconfirmed``;
3. those inliers reproject within ``max_reprojection`` pixels (at 1024) with the returned pose;
4. the PnP covariance exists and its 1-sigma position is at most ``max_sigma_position`` of the
   depth and its 1-sigma rotation at most ``max_sigma_rotation`` degrees;
5. the refinement moved the PnP pose by at most ``max_shift_position`` of the depth and
   ``max_shift_rotation`` degrees.

The defaults were chosen on the street of ``dran demo`` and checked on a second street
(``benchmarks/bench_confidence.py``, docs/trust.md §4). The bound on few inliers comes from maps
of thousands of keyframes (``benchmarks/bench_scale.py``) and the held-out streets of
``benchmarks/bench_suite.py``: there a look-alike place elsewhere in the map gives a PnP pose
hundreds of metres off with 13 to 51 inliers, at most 27 % of its matches, while every correct
pose with fewer than 40 inliers had at least 29 % of them; every one of those wrong poses that
passed the other bounds was unconfirmed, and every correct unconfirmed one that passed them had
at least 27 %.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose

from .checks import pose_shift, reprojection_errors

#: The longer image side at which ``Confidence.reprojection`` is measured.
REPROJECTION_SIZE = 1024


@dataclass(frozen=True)
class Confidence:
    """The measures of one pose that :class:`ReliabilityRule` judges (see the module docstring).

    Attributes:
        num_inliers, num_matches: the winning PnP's (0 without a PnP pose).
        inlier_ratio: ``num_inliers / num_matches`` (0 without matches).
        reprojection: median reprojection error of the PnP inliers with the pose, pixels at a
            longer image side of 1024 (inf without inliers).
        sigma_position: 1-sigma camera centre uncertainty, map units (inf without covariance).
        sigma_rotation: 1-sigma rotation uncertainty, degrees (inf without covariance).
        pnp_sigma_position, pnp_sigma_rotation: those of the PnP pose's covariance.
        shift_position, shift_rotation: distance (map units) and angle (degrees) from the PnP
            pose to the pose (0 for the PnP pose itself; inf without a PnP pose).
        depth: median depth of the winning keyframe's points in the camera, map units.
        cost: the LM's final cost at its finest level (nan without a refinement).
        unconfirmed: a PnP pose whose refinement failed or was rejected.
    """

    num_inliers: int
    num_matches: int
    inlier_ratio: float
    reprojection: float
    sigma_position: float
    sigma_rotation: float
    pnp_sigma_position: float
    pnp_sigma_rotation: float
    shift_position: float
    shift_rotation: float
    depth: float
    cost: float
    unconfirmed: bool = False

    def to_record(self) -> dict:
        """Plain data (JSON-serialisable; inf and nan as JSON's Infinity and NaN)."""
        return asdict(self)

    @classmethod
    def from_record(cls, record: Mapping) -> Confidence:
        """The inverse of :meth:`to_record` (a record without ``unconfirmed``: False)."""
        return cls(**{name: record[name] for name in cls.__dataclass_fields__ if name in record})


def covariance_sizes(covariance: np.ndarray | None) -> tuple[float, float]:
    """1-sigma ``(position in map units, rotation in degrees)`` of a ``(6, 6)`` pose covariance
    (translation first): square roots of the largest eigenvalues of its diagonal blocks; inf
    for None or a non-finite covariance."""
    if covariance is None or not np.isfinite(covariance).all():
        return math.inf, math.inf
    position = np.linalg.eigvalsh(covariance[:3, :3])[-1]
    rotation = np.linalg.eigvalsh(covariance[3:, 3:])[-1]
    return float(np.sqrt(max(position, 0.0))), math.degrees(np.sqrt(max(rotation, 0.0)))


def measure(
    q_from_world: Pose,
    camera: Camera,
    covariance: np.ndarray | None,
    depth: float,
    pnp_pose: Pose | None = None,
    pnp_covariance: np.ndarray | None = None,
    inliers: tuple[torch.Tensor, torch.Tensor] | None = None,
    num_matches: int = 0,
    cost: float = math.nan,
    unconfirmed: bool = False,
) -> Confidence:
    """The :class:`Confidence` of the pose ``q_from_world``.

    Args:
        q_from_world: the returned pose; camera: the query camera of the network input.
        covariance: ``(6, 6)`` covariance of the pose (translation first), or None.
        depth: median scene depth in the camera (map units).
        pnp_pose: the winning PnP's pose; pnp_covariance: its covariance; inliers: its inliers
            ``(p2d (K, 2), p3d (K, 3))``; num_matches: its matches (None / 0 without a PnP
            pose).
        cost: the LM's final cost at the finest level.
        unconfirmed: the pose is ``pnp_pose`` after its refinement failed or was rejected.
    """
    num_inliers = 0 if inliers is None else len(inliers[0])
    reprojection = math.inf
    if num_inliers:
        errors = reprojection_errors(camera, q_from_world, *inliers)
        reprojection = float(errors.median()) * REPROJECTION_SIZE / float(camera.size.max())
    shift_position = shift_rotation = math.inf
    if pnp_pose is not None:
        shift_position, shift_rotation = pose_shift(q_from_world, pnp_pose)
    sigma_position, sigma_rotation = covariance_sizes(covariance)
    pnp_sigma_position, pnp_sigma_rotation = covariance_sizes(pnp_covariance)
    return Confidence(
        num_inliers=num_inliers,
        num_matches=int(num_matches),
        inlier_ratio=num_inliers / num_matches if num_matches else 0.0,
        reprojection=reprojection,
        sigma_position=sigma_position,
        sigma_rotation=sigma_rotation,
        pnp_sigma_position=pnp_sigma_position,
        pnp_sigma_rotation=pnp_sigma_rotation,
        shift_position=shift_position,
        shift_rotation=shift_rotation,
        depth=float(depth),
        cost=float(cost),
        unconfirmed=bool(unconfirmed),
    )


#: The statuses whose pose comes from the sparse matches.
SUPPORTED_STATUSES = ("refined", "pnp_only")


@dataclass(frozen=True)
class ReliabilityRule:
    """The documented bounds of the ``reliable`` flag (module docstring, items 1-5).

    Attributes:
        min_inliers, min_inlier_ratio: PnP inliers and their share of the matches.
        few_inliers, few_inliers_ratio: below ``few_inliers`` inliers, or unconfirmed, the share
            of the matches the inliers need.
        max_reprojection: median reprojection error of the inliers, pixels at 1024.
        max_sigma_position: the PnP's 1-sigma position over the depth; max_sigma_rotation: its
            1-sigma rotation, degrees.
        max_shift_position: refined-to-PnP camera distance over the depth;
            max_shift_rotation: their angle, degrees.
    """

    min_inliers: int = 20
    min_inlier_ratio: float = 0.1
    few_inliers: int = 40
    few_inliers_ratio: float = 0.25
    max_reprojection: float = 8.0
    max_sigma_position: float = 0.007
    max_sigma_rotation: float = 0.6
    max_shift_position: float = 0.1
    max_shift_rotation: float = 5.0

    def problem(self, status: str, confidence: Confidence | None) -> str:
        """Why a pose of ``status`` with ``confidence`` is not reliable; "" when it is."""
        if status not in SUPPORTED_STATUSES or confidence is None:
            return f"status {status}: not a pose from the sparse matches"
        c = confidence
        checks = (
            (
                c.num_inliers >= self.min_inliers,
                f"{c.num_inliers} PnP inliers < {self.min_inliers}",
            ),
            (
                c.inlier_ratio >= self.min_inlier_ratio,
                f"inlier ratio {c.inlier_ratio:.3f} < {self.min_inlier_ratio}",
            ),
            (
                c.num_inliers >= self.few_inliers or c.inlier_ratio >= self.few_inliers_ratio,
                f"{c.num_inliers} PnP inliers, {c.inlier_ratio:.3f} of the matches: fewer than "
                f"{self.few_inliers} need {self.few_inliers_ratio}",
            ),
            (
                not c.unconfirmed or c.inlier_ratio >= self.few_inliers_ratio,
                f"a PnP pose its refinement did not confirm, {c.inlier_ratio:.3f} of the matches "
                f"inliers < {self.few_inliers_ratio}",
            ),
            (
                c.reprojection <= self.max_reprojection,
                f"inliers reproject {c.reprojection:.3g} px (at {REPROJECTION_SIZE}) > "
                f"{self.max_reprojection}",
            ),
            (
                c.pnp_sigma_position <= self.max_sigma_position * c.depth,
                f"PnP 1-sigma position {c.pnp_sigma_position:.3g} > {self.max_sigma_position} x "
                f"depth {c.depth:.3g}",
            ),
            (
                c.pnp_sigma_rotation <= self.max_sigma_rotation,
                f"PnP 1-sigma rotation {c.pnp_sigma_rotation:.3g} deg > {self.max_sigma_rotation}",
            ),
            (
                c.shift_position <= self.max_shift_position * c.depth,
                f"moved {c.shift_position:.3g} from the PnP pose > {self.max_shift_position} x "
                f"depth {c.depth:.3g}",
            ),
            (
                c.shift_rotation <= self.max_shift_rotation,
                f"turned {c.shift_rotation:.3g} deg from the PnP pose > {self.max_shift_rotation}",
            ),
        )
        return "; ".join(message for ok, message in checks if not ok)


DEFAULT_RULE = ReliabilityRule()
