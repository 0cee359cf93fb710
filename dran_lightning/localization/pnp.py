"""Absolute pose from 2D-3D matches: pycolmap LO-RANSAC P3P + nonlinear refinement.

``pycolmap.estimate_and_refine_absolute_pose`` always returns a pose (six "inliers" on pure
noise), so the result is gated here: at least ``min_matches`` correspondences before RANSAC and
at least ``min_inliers`` inliers after. The reference (OpenCV P3P RANSAC, spec 4.2 step 8) uses
more than 12 matches and at least 5 inliers; with pycolmap a gate of 5 would never fail, so the
default inlier gate is 12.

Pixels are in our convention ((0, 0) = centre of the top-left pixel); they cross into COLMAP's
through ``Camera.pixels_to_colmap`` and the camera through ``Camera.to_colmap``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose


@dataclass(frozen=True)
class PnPResult:
    """Outcome of one PnP + RANSAC.

    Attributes:
        success: enough matches and inliers.
        q_from_world: the estimated world-to-camera pose (float64), None when RANSAC ran on too
            few matches.
        num_matches: correspondences given.
        num_inliers: RANSAC inliers (0 when not run).
        inlier_mask: ``(num_matches,)`` bool.
    """

    success: bool
    q_from_world: Pose | None
    num_matches: int
    num_inliers: int
    inlier_mask: np.ndarray


def estimate_pose_pnp(
    p2d: np.ndarray | torch.Tensor,
    p3d: np.ndarray | torch.Tensor,
    camera: Camera,
    max_error: float = 12.0,
    min_matches: int = 12,
    min_inliers: int = 12,
    max_trials: int = 10000,
    seed: int = 0,
) -> PnPResult:
    """Estimate a camera pose from matches.

    Args:
        p2d: ``(M, 2)`` pixel coordinates in the image of ``camera``.
        p3d: ``(M, 3)`` world coordinates.
        camera: the query camera, unbatched.
        max_error: RANSAC inlier threshold in pixels.
        min_matches: fewer matches than this is a failure without RANSAC.
        min_inliers: fewer inliers than this is a failure (the pose is still returned).
        max_trials: RANSAC iteration cap.
        seed: RANSAC seed (fixed so that runs are reproducible; -1 = random).

    Returns:
        :class:`PnPResult`.
    """
    import pycolmap

    p2d = np.asarray(torch.as_tensor(p2d).detach().cpu().double(), dtype=np.float64)
    p3d = np.asarray(torch.as_tensor(p3d).detach().cpu().double(), dtype=np.float64)
    if p2d.ndim != 2 or p2d.shape[1] != 2 or p3d.shape != (len(p2d), 3):
        raise ValueError(f"expected p2d (M, 2) and p3d (M, 3), got {p2d.shape} and {p3d.shape}")
    num = len(p2d)
    none = np.zeros(num, dtype=bool)
    if num < max(min_matches, 4):
        return PnPResult(False, None, num, 0, none)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = float(max_error)
    estimation.ransac.max_num_trials = int(max_trials)
    estimation.ransac.random_seed = int(seed)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    ret = pycolmap.estimate_and_refine_absolute_pose(
        Camera.pixels_to_colmap(p2d), p3d, camera.to_colmap(), estimation, refinement
    )
    if ret is None:
        return PnPResult(False, None, num, 0, none)
    inliers = np.asarray(ret["inlier_mask"], dtype=bool)
    num_inliers = int(ret["num_inliers"])
    pose = Pose.from_pycolmap(ret["cam_from_world"])
    return PnPResult(num_inliers >= min_inliers, pose, num, num_inliers, inliers)
