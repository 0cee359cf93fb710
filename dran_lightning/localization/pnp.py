"""Absolute pose from 2D-3D matches: two RANSAC backends with the same result type.

- :func:`estimate_pose_pnp` (ours): pycolmap LO-RANSAC P3P + nonlinear refinement.
  ``pycolmap.estimate_and_refine_absolute_pose`` always returns a pose (six "inliers" on pure
  noise), so the result is gated here: at least ``min_matches`` correspondences before RANSAC
  and at least ``min_inliers`` inliers after. With pycolmap the reference's gate of 5 inliers
  would never fail, so the default inlier gate is 12. The pose comes with its covariance
  (:func:`covariance_from_pycolmap`).
- :func:`estimate_pose_opencv` (the reference, docs/reference.md §4.2 step 8): OpenCV's classic
  ``solvePnPRansac`` with ``SOLVEPNP_P3P`` (5000 iterations, 12 px, confidence 0.99), run only on
  more than 12 matches; with at least 5 inliers the pose is refined by ``solvePnP``
  (``SOLVEPNP_ITERATIVE``, Levenberg-Marquardt from the RANSAC pose) on the inliers. The
  intrinsics are ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` of the camera as given and the
  distortion ``[k1, k2, 0, 0]`` (its tangential terms are dropped, as the reference does).

Pixels are in our convention ((0, 0) = centre of the top-left pixel). OpenCV's pinhole model uses
the same convention, so ``p2d`` and ``K`` go to OpenCV unchanged; for pycolmap they cross into
COLMAP's through ``Camera.pixels_to_colmap`` and the camera through ``Camera.to_colmap``.

Both backends are seeded or deterministic: the same matches give the same pose. OpenCV's RANSAC
seeds its own generator with a fixed value at each call, so its minimal samples, and with them
the inliers near the threshold, depend on the order of the matches: the reference's order is
``LocalizerOptions.match_order`` "reference" (docs/reference.md §4.1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose

PnPBackend = Literal["pycolmap", "opencv"]


@dataclass(frozen=True)
class PnPResult:
    """Outcome of one PnP + RANSAC.

    Attributes:
        success: enough matches and inliers.
        q_from_world: the estimated world-to-camera pose (float64), None when RANSAC did not run
            (too few matches) or found no pose.
        num_matches: correspondences given.
        num_inliers: RANSAC inliers (0 when not run).
        inlier_mask: ``(num_matches,)`` bool.
        covariance: ``(6, 6)`` float64 covariance of the pose in the tangent space of
            :meth:`Pose.retract` (translation first, left perturbation of ``q_from_world``),
            scaled by the inliers' reprojection variance; None when the backend gives none.
    """

    success: bool
    q_from_world: Pose | None
    num_matches: int
    num_inliers: int
    inlier_mask: np.ndarray
    covariance: np.ndarray | None = None


def _as_arrays(p2d, p3d) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 2)`` and ``(M, 3)`` float64 arrays from arrays or tensors, shapes checked."""
    p2d = np.asarray(torch.as_tensor(p2d).detach().cpu().double(), dtype=np.float64)
    p3d = np.asarray(torch.as_tensor(p3d).detach().cpu().double(), dtype=np.float64)
    if p2d.ndim != 2 or p2d.shape[1] != 2 or p3d.shape != (len(p2d), 3):
        raise ValueError(f"expected p2d (M, 2) and p3d (M, 3), got {p2d.shape} and {p3d.shape}")
    return p2d, p3d


def _not_run(num: int) -> PnPResult:
    return PnPResult(False, None, num, 0, np.zeros(num, dtype=bool))


def covariance_from_pycolmap(
    covariance: np.ndarray, q_from_world: Pose, squared_errors: np.ndarray, loss_scale: float
) -> np.ndarray | None:
    """Our ``(6, 6)`` pose covariance from the one pycolmap's PnP refinement returns.

    pycolmap (Ceres) gives the covariance of ``(theta, dt_c)``: ``theta`` the rotation tangent
    of Ceres' quaternion manifold (``R <- exp(2 theta) R``: half the rotation vector, on the
    left), then the translation ``t <- t + dt_c``, for residuals of unit variance in pixels,
    robustified by its Cauchy loss of scale ``a`` (weights ``1 / (1 + e^2 / a^2)``). Our tangent
    is :meth:`Pose.retract`'s, ``R <- exp(w) R``, ``t <- exp(w) t + dt``: ``w = 2 theta`` and
    ``dt = dt_c + t x w`` to first order. The result is then scaled by the weighted residual
    variance ``sum_i w_i e_i^2 / (2 sum_i w_i - 6)`` of the inliers (``e_i`` their reprojection
    errors at the refined pose), so that it predicts the spread of the pose under the actual
    noise of the matches (``tests/localization/test_pnp.py`` checks it against repeated noisy
    estimates).

    Args:
        covariance: pycolmap's ``(6, 6)``; q_from_world: the refined pose.
        squared_errors: ``(K,)`` squared reprojection errors of the inliers, pixels^2.
        loss_scale: the refinement's ``loss_function_scale`` (pixels).

    Returns:
        ``(6, 6)`` float64, None with fewer residuals than degrees of freedom.
    """
    weights = 1.0 / (1.0 + squared_errors / loss_scale**2)
    dof = 2.0 * weights.sum() - 6.0
    if not dof > 0:
        return None
    variance = float((weights * squared_errors).sum() / dof)
    t = q_from_world.t.double().numpy()
    t_cross = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    to_ours = np.zeros((6, 6))  # rows (dt, w), columns (theta, dt_c)
    to_ours[:3, :3], to_ours[:3, 3:], to_ours[3:, :3] = 2.0 * t_cross, np.eye(3), 2.0 * np.eye(3)
    converted = variance * to_ours @ np.asarray(covariance, dtype=np.float64) @ to_ours.T
    return (converted + converted.T) / 2


def estimate_pose_pnp(
    p2d: np.ndarray | torch.Tensor,
    p3d: np.ndarray | torch.Tensor,
    camera: Camera,
    max_error: float = 12.0,
    min_matches: int = 12,
    min_inliers: int = 12,
    max_trials: int = 10000,
    seed: int = 0,
    min_inlier_ratio: float = 0.0,
) -> PnPResult:
    """Estimate a camera pose from matches with pycolmap (our default backend).

    Args:
        p2d: ``(M, 2)`` pixel coordinates in the image of ``camera``.
        p3d: ``(M, 3)`` world coordinates.
        camera: the query camera, unbatched.
        max_error: RANSAC inlier threshold in pixels.
        min_matches: fewer matches than this is a failure without RANSAC.
        min_inliers: fewer inliers than this is a failure (the pose is still returned).
        max_trials: RANSAC iteration cap.
        seed: RANSAC seed (fixed so that runs are reproducible; -1 = random).
        min_inlier_ratio: a smaller share of inliers among the matches is a failure too (the
            pose is still returned).

    Returns:
        :class:`PnPResult`.
    """
    import pycolmap

    p2d, p3d = _as_arrays(p2d, p3d)
    num = len(p2d)
    if num < max(min_matches, 4):
        return _not_run(num)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = float(max_error)
    estimation.ransac.max_num_trials = int(max_trials)
    estimation.ransac.random_seed = int(seed)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    ret = pycolmap.estimate_and_refine_absolute_pose(
        Camera.pixels_to_colmap(p2d), p3d, camera.to_colmap(), estimation, refinement,
        return_covariance=True,
    )  # fmt: skip
    if ret is None:
        return _not_run(num)
    inliers = np.asarray(ret["inlier_mask"], dtype=bool)
    num_inliers = int(ret["num_inliers"])
    pose = Pose.from_pycolmap(ret["cam_from_world"])
    covariance = None
    if ret.get("covariance") is not None:
        projected, _ = camera.to("cpu", torch.float64).project(
            pose.transform(torch.from_numpy(p3d[inliers]))
        )
        squared = (projected.numpy() - p2d[inliers]) ** 2
        covariance = covariance_from_pycolmap(
            ret["covariance"], pose, squared.sum(-1), refinement.loss_function_scale
        )
    success = num_inliers >= min_inliers and num_inliers >= min_inlier_ratio * num
    return PnPResult(success, pose, num, num_inliers, inliers, covariance)


def opencv_intrinsics(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The reference's OpenCV camera of ``camera`` (unbatched): ``K`` (3, 3) and the distortion
    ``[k1, k2, 0, 0]`` (4,), float64, principal point in our (= OpenCV's) pixel convention."""
    if camera.shape != ():
        raise ValueError(f"expected an unbatched camera, got shape {tuple(camera.shape)}")
    (fx, fy), (cx, cy) = camera.f.tolist(), camera.c.tolist()
    k1, k2 = camera.dist[:2].tolist()
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, 0.0, 0.0])


def estimate_pose_opencv(
    p2d: np.ndarray | torch.Tensor,
    p3d: np.ndarray | torch.Tensor,
    camera: Camera,
    max_error: float = 12.0,
    min_matches: int = 13,
    min_inliers: int = 5,
    max_trials: int = 5000,
    confidence: float = 0.99,
    min_inlier_ratio: float = 0.0,
) -> PnPResult:
    """Estimate a camera pose as the reference does: OpenCV P3P RANSAC, then ``solvePnP``.

    The defaults are the reference's gates (docs/reference.md §4.2 step 8): RANSAC runs on at least
    13 (more than 12) matches, a pose needs at least 5 inliers, the threshold is 12 px at the
    resolution of ``camera`` (not scaled), 5000 iterations, confidence 0.99. The 2D points go to
    OpenCV as float32 and the 3D points as float64, as in the reference.

    Args:
        p2d: ``(M, 2)`` pixel coordinates in the image of ``camera``; p3d: ``(M, 3)`` world.
        camera: the query camera, unbatched (see :func:`opencv_intrinsics`).
        max_error: RANSAC reprojection threshold in pixels.
        min_matches: fewer matches than this is a failure without RANSAC.
        min_inliers: fewer RANSAC inliers than this is a failure (the RANSAC pose, unrefined,
            is still returned).
        max_trials, confidence: RANSAC's iterations and confidence.
        min_inlier_ratio: a smaller share of inliers among the matches is a failure too (not
            in the reference, whose value is 0; the RANSAC pose is still returned).

    Returns:
        :class:`PnPResult`; ``success`` also needs the refinement to succeed.
    """
    import cv2

    p2d, p3d = _as_arrays(p2d, p3d)
    num = len(p2d)
    if num < max(min_matches, 4):  # OpenCV needs 4 points
        return _not_run(num)
    K, dist = opencv_intrinsics(camera)
    image_points = p2d.astype(np.float32)[:, None]
    object_points = p3d[:, None]
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        object_points, image_points, K, dist, iterationsCount=int(max_trials),
        reprojectionError=float(max_error), confidence=float(confidence), flags=cv2.SOLVEPNP_P3P,
    )  # fmt: skip
    if not found or inliers is None:
        return _not_run(num)
    index = inliers.reshape(-1)
    mask = np.zeros(num, dtype=bool)
    mask[index] = True
    success = len(index) >= min_inliers and len(index) >= min_inlier_ratio * num
    if success:
        success, rvec, tvec = cv2.solvePnP(
            object_points[index], image_points[index], K, dist, rvec, tvec,
            useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
        )  # fmt: skip
    R = torch.from_numpy(cv2.Rodrigues(rvec)[0])
    pose = Pose(R, torch.from_numpy(np.asarray(tvec, dtype=np.float64).reshape(3)))
    return PnPResult(bool(success), pose, num, len(index), mask)


#: The backends by name (same leading arguments and result type; each has its own default gates).
PNP_BACKENDS = {"pycolmap": estimate_pose_pnp, "opencv": estimate_pose_opencv}
