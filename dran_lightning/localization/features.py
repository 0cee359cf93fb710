"""Image preparation and sparse sampling of the network's maps at projected 3D points.

Images are resized so that the longer side is at most ``resize_max`` (the reference resizes to
1024 "by max"), then cropped top-left to a multiple of 16 so that every level of the network has
an exact size (stride 1: ``W``, stride 4: ``W/4``, stride 16: ``W/16``); the camera follows both
steps (``Camera.scale`` with the effective per-axis ratio, ``Camera.crop``).

Sampling follows spec 4.2 step 2 and 5.8: the points are projected with the keyframe's pose and
camera scaled to each level, features and confidences are sampled bilinearly with a border pad,
features are then L2-normalised; the hypercolumn is sampled at the stride-4 projection. A point
is kept only if it is valid at every level and in the hypercolumn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dran_lightning.geometry import Camera, Pose, interpolate
from dran_lightning.io.images import resize_image

STRIDES = (1, 4, 16)
HYPERCOLUMN_STRIDE = 4
MULTIPLE = 16


def prepare_image(
    image: np.ndarray, camera: Camera, resize_max: int | None = 1024
) -> tuple[torch.Tensor, Camera]:
    """Resize (longer side <= ``resize_max``) and crop to a multiple of 16.

    Args:
        image: ``(H, W, 3)`` float32 RGB in [0, 1].
        camera: the unbatched camera of ``image`` (its size must match).
        resize_max: bound on the longer side; None keeps the size.

    Returns:
        ``(3, H', W')`` float32 tensor and the camera of that tensor (float64).

    Raises:
        ValueError: wrong image shape, camera size different from the image size, or an image
            smaller than 16 pixels after resizing.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
    h, w = image.shape[:2]
    cam_w, cam_h = (round(v) for v in camera.size.tolist())
    if (cam_w, cam_h) != (w, h):
        raise ValueError(f"image is {w}x{h} but its camera says {cam_w}x{cam_h}")
    camera = camera.double()
    if resize_max is not None and max(h, w) > resize_max:
        s = resize_max / max(h, w)
        new_w, new_h = round(w * s), round(h * s)
        image = resize_image(image, size=(new_w, new_h))
        camera = camera.scale(torch.tensor([new_w / w, new_h / h], dtype=torch.float64))
        h, w = new_h, new_w
    crop_w, crop_h = (w // MULTIPLE) * MULTIPLE, (h // MULTIPLE) * MULTIPLE
    if crop_w == 0 or crop_h == 0:
        raise ValueError(f"image of {w}x{h} pixels is smaller than {MULTIPLE} pixels")
    if (crop_w, crop_h) != (w, h):
        image = image[:crop_h, :crop_w]
        camera = camera.crop(torch.zeros(2), torch.tensor([crop_w, crop_h]))
    tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()
    return tensor, camera


@dataclass(frozen=True)
class SparseSamples:
    """Samples of one image's maps at N points.

    Attributes:
        valid: ``(N,)`` bool, valid at every level and in the hypercolumn.
        hypercolumn: ``(N, Ch)``; features: per level ``(N, C_l)`` L2-normalised;
        confidences: per level ``(N,)``. Rows of invalid points are meaningless.
    """

    valid: torch.Tensor
    hypercolumn: torch.Tensor
    features: tuple[torch.Tensor, ...]
    confidences: tuple[torch.Tensor, ...]


def sample_at_points(
    hypercolumn: torch.Tensor,
    features: list[torch.Tensor],
    confidences: list[torch.Tensor],
    camera: Camera,
    cam_from_world: Pose,
    p3d: torch.Tensor,
    pad: int,
) -> SparseSamples:
    """Sample one image's maps at the projections of world points.

    Args:
        hypercolumn: ``(Ch, H/4, W/4)``.
        features: per level fine to coarse ``(C_l, H/s, W/s)``; confidences ``(1, H/s, W/s)``.
        camera: the camera of the network input (``H x W``), unbatched.
        cam_from_world: the image's pose, unbatched.
        p3d: ``(N, 3)`` world points.
        pad: border in pixels (at each level) inside which samples are invalid.
    """
    dtype, device = features[0].dtype, features[0].device
    p3d_cam = cam_from_world.to(device, torch.float64).transform(p3d.to(device, torch.float64))
    camera = camera.to(device, torch.float64)

    def project(stride: int) -> tuple[torch.Tensor, torch.Tensor]:
        p2d, visible = camera.scale(1.0 / stride).project(p3d_cam)
        return p2d.to(dtype)[None], visible

    p2d, valid = project(HYPERCOLUMN_STRIDE)
    hc, inside, _ = interpolate(hypercolumn[None].to(dtype), p2d, pad=pad)
    valid = valid & inside[0]
    feats, confs = [], []
    for fmap, cmap, stride in zip(features, confidences, STRIDES):
        p2d, visible = project(stride)
        values, inside, _ = interpolate(torch.cat([fmap, cmap])[None], p2d, pad=pad)
        valid = valid & visible & inside[0]
        feats.append(F.normalize(values[0, :, :-1], dim=-1))
        confs.append(values[0, :, -1])
    return SparseSamples(valid, hc[0], tuple(feats), tuple(confs))
