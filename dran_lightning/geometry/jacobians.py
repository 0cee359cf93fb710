"""Analytic Jacobians of projections with respect to the pose (Kornia has none).

The perturbation is the one of :meth:`Pose.retract`: on the left, translation first,
``T <- exp(delta) o T`` with ``delta = (dt, dw)``, so a camera-frame point ``x`` moves by
``d x / d delta = [I | -[x]x]`` at ``delta = 0``.
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import vector_to_skew_symmetric_matrix

from .camera import Camera

__all__ = ["J_p2d_pose", "J_p3d_pose"]


def J_p3d_pose(p3d_cam: torch.Tensor) -> torch.Tensor:
    """d camera-frame point / d left pose update, (..., N, 3) -> (..., N, 3, 6)."""
    eye = torch.eye(3, dtype=p3d_cam.dtype, device=p3d_cam.device).expand(*p3d_cam.shape, 3)
    skew = vector_to_skew_symmetric_matrix(p3d_cam.reshape(-1, 3)).view(*p3d_cam.shape, 3)
    return torch.cat([eye, -skew], -1)


def J_p2d_pose(camera: Camera, p3d_cam: torch.Tensor) -> torch.Tensor:
    """Jacobian of the projected pixel w.r.t. the left pose update.

    Args:
        camera: camera with batch shape (...).
        p3d_cam: points already in the camera frame, (..., N, 3).

    Returns:
        (..., N, 2, 6), columns (tx, ty, tz, wx, wy, wz).
    """
    return camera.J_project(p3d_cam) @ J_p3d_pose(p3d_cam)
