"""Pinhole lifting and projection of the procedural world (numpy, float64).

``K`` is an intrinsic matrix in the library's pixel convention ((0, 0) = centre of the top-left
pixel), ``(3, 3)`` or one per point ``(N, 3, 3)``; the world's cameras have no skew or distortion.
COLMAP's half-pixel shift is applied by ``Camera`` where the world's cameras and keypoints leave
for COLMAP, not here.
"""

from __future__ import annotations

import numpy as np


def _focal_and_centre(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(fx, fy)`` and ``(cx, cy)``, each ``(..., 2)``."""
    return np.stack([K[..., 0, 0], K[..., 1, 1]], -1), K[..., :2, 2]


def lift(K: np.ndarray, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points ``(N, 3)`` of pixels ``xy (N, 2)`` at depths ``depth (N,)``."""
    f, c = _focal_and_centre(K)
    depth = np.asarray(depth)
    return np.concatenate([(xy - c) / f * depth[:, None], depth[:, None]], 1)


def project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` of camera-frame points ``p_cam (N, 3)`` (inf/nan where ``z`` is 0)."""
    f, c = _focal_and_centre(K)
    return f * (p_cam[..., :2] / p_cam[..., 2:]) + c
