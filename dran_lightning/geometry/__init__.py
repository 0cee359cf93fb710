"""Geometry: batched Pose and Camera values, interpolation of dense maps, analytic Jacobians."""

from .camera import CAMERA_MODELS, Camera
from .interpolation import interpolate, sample_map, valid_points
from .jacobians import J_p2d_pose, J_p3d_pose
from .pose import Pose, so3_exp

__all__ = [
    "CAMERA_MODELS",
    "Camera",
    "J_p2d_pose",
    "J_p3d_pose",
    "Pose",
    "interpolate",
    "sample_map",
    "so3_exp",
    "valid_points",
]
