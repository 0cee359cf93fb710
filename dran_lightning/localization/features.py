"""Image preparation, sparse sampling of the network's maps at projected 3D points, and the pixel
of a hypercolumn match.

Resizing (``prepare_image``), two modes:

- ``"ours"``: the longer side is brought to at most ``resize_max`` with ``INTER_AREA``, then the
  image is cropped top-left to a multiple of 16 so that every level of the network has an exact
  size (stride 1: ``W``, stride 4: ``W/4``, stride 16: ``W/16``); the camera follows both steps
  (``Camera.scale`` with the effective per-axis ratio ``new / old``, ``Camera.crop``).
- ``"reference"`` (docs/reference.md §8.3 step 4): only an image whose longer side exceeds
  ``resize_max`` is resized, with ``INTER_LINEAR``, to ``round(W s) x round(H s)``,
  ``s = resize_max / max(H, W)``; the camera is scaled by the un-rounded ``s`` on both axes
  (docs/reference.md §10.8); no crop (the maps then have the sizes the network gives a size that is
  not a multiple of 16).

Sampling follows docs/reference.md §4.2 steps 3-4 and 5.8: the points are projected with the
keyframe's pose and camera scaled to each level, features and confidences are sampled bilinearly
with a border pad, features are then L2-normalised; the hypercolumn is sampled at the stride-4
projection. The validity is kept in two parts (:class:`SparseSamples`): in the hypercolumn (the
points the reference matches) and at every LM level (the points the reference's LM observes). Two
point sets (:func:`select_points`): ``"ours"`` keeps the points valid in both; ``"reference"`` keeps
every point valid in the hypercolumn and marks which of them the LM may use.

The pixel of a match (:func:`match_pixels`): cell ``a`` of the stride-4 map covers pixels
``4a .. 4a + 3``, whose centre is ``4a + 1.5`` (``"center"``, ours). The reference
(docs/reference.md §4.2 step 7) takes ``a * r + r / 2`` with the ratio ``r`` of image to map size,
nominally ``4a + 2`` (0.5 px off under the pixel-centre-at-integer convention), and with the axes of
``r`` swapped: x gets ``H / h`` and y ``W / w`` (docs/reference.md §10.3), which only matters when
the two ratios differ; ``"reference"`` reproduces it exactly.

The network call (:func:`run_network`) is the one the map's keyframes and the queries both go
through, so that a keyframe's descriptors and maps are those its image would get as a query.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from dran_lightning.geometry import Camera, Pose, interpolate
from dran_lightning.io.images import resize_image
from dran_lightning.models import NetOutput
from dran_lightning.models.retrieval import regional_descriptor

STRIDES = (1, 4, 16)
HYPERCOLUMN_STRIDE = 4
MULTIPLE = 16
MIN_SIZE = 16

ResizeMode = Literal["ours", "reference"]
PointSet = Literal["ours", "reference"]
MatchPixel = Literal["center", "reference"]
Descriptor = Literal["regions", "global"]
RESIZE_MODES = ("ours", "reference")
POINT_SETS = ("ours", "reference")
MATCH_PIXELS = ("center", "reference")
DESCRIPTORS = ("regions", "global")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def prepare_image(
    image: np.ndarray,
    camera: Camera,
    resize_max: int | None = 1024,
    resize: ResizeMode = "ours",
) -> tuple[torch.Tensor, Camera]:
    """Resize (longer side <= ``resize_max``) and, in our mode, crop to a multiple of 16.

    Args:
        image: ``(H, W, 3)`` float32 RGB in [0, 1].
        camera: the unbatched camera of ``image`` (its size must match).
        resize_max: bound on the longer side; None keeps the size.
        resize: "ours" or "reference" (see the module docstring).

    Returns:
        ``(3, H', W')`` float32 tensor and the camera of that tensor (float64).

    Raises:
        ValueError: wrong image shape, camera size different from the image size, an unknown
            mode, or an image smaller than 16 pixels after resizing.
    """
    _check_choice("resize", resize, RESIZE_MODES)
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
        if resize == "reference":
            image = resize_image(image, size=(new_w, new_h), interpolation="linear")
            camera = camera.scale(s)
        else:
            image = resize_image(image, size=(new_w, new_h))
            camera = camera.scale(torch.tensor([new_w / w, new_h / h], dtype=torch.float64))
        h, w = new_h, new_w
    multiple = MULTIPLE if resize == "ours" else 1
    crop_w, crop_h = (w // multiple) * multiple, (h // multiple) * multiple
    if min(crop_w, crop_h) < MIN_SIZE:
        raise ValueError(f"image of {w}x{h} pixels is smaller than {MIN_SIZE} pixels")
    if (crop_w, crop_h) != (w, h):
        image = image[:crop_h, :crop_w]
        camera = camera.crop(torch.zeros(2), torch.tensor([crop_w, crop_h]))
    tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()
    return tensor, camera


def run_network(
    net: torch.nn.Module,
    images: torch.Tensor,
    hypercolumn: Literal["full", "light"],
    scales: Sequence[float],
    compute_dtype: torch.dtype | None,
    device: torch.device,
    channels_last: bool = True,
    *,
    descriptor: Descriptor,
) -> NetOutput:
    """The network's pass over prepared images, for the map's keyframes and the queries alike.

    Args:
        net: a ``DRANNet`` (or a module with its ``forward`` signature).
        images: ``(B, 3, H, W)`` float32 RGB in [0, 1], one size (``prepare_image``'s output).
        hypercolumn: "full" or "light", the database's kind.
        scales: image scales of the global descriptor (``database.descriptor_scales``).
        compute_dtype: network compute dtype (None = float32).
        device: where the network runs.
        channels_last: hand the network channels-last images (see ``DRANNet.forward``).
        descriptor: the retrieval descriptor, the database's kind: "regions" (ours,
            ``models.retrieval.regional_descriptor`` of the hypercolumn; the frozen conv5 is then
            not run) or "global" (the network's GeM of conv5 at ``scales``, the reference's).

    Returns:
        The :class:`NetOutput` with the retrieval descriptor as ``global_descriptor``, the
        hypercolumn and the features.
    """
    _check_choice("descriptor", descriptor, DESCRIPTORS)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    wanted = ("hypercolumn", "features") + (("global",) if descriptor == "global" else ())
    out = net(
        images.to(device).contiguous(memory_format=layout),
        outputs=wanted,
        hypercolumn=hypercolumn,
        scales=scales,
        compute_dtype=compute_dtype,
    )
    if descriptor == "regions":
        out = replace(out, global_descriptor=regional_descriptor(out.hypercolumn))
    return out


@dataclass(frozen=True)
class SparseSamples:
    """Samples of one image's maps at N points.

    Attributes:
        hypercolumn_valid: ``(N,)`` bool, valid in the stride-4 hypercolumn: in front of the
            camera, distortion-valid, inside the image and inside the pad of that map.
        levels_valid: ``(N,)`` bool, valid (the same tests) at every feature level.
        hypercolumn: ``(N, Ch)``; features: per level ``(N, C_l)`` L2-normalised;
        confidences: per level ``(N,)``. Rows of invalid points are meaningless.
    """

    hypercolumn_valid: torch.Tensor
    levels_valid: torch.Tensor
    hypercolumn: torch.Tensor
    features: tuple[torch.Tensor, ...]
    confidences: tuple[torch.Tensor, ...]

    @property
    def valid(self) -> torch.Tensor:
        """``(N,)`` bool, valid in the hypercolumn and at every level."""
        return self.hypercolumn_valid & self.levels_valid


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

    p2d, visible = project(HYPERCOLUMN_STRIDE)
    hc, inside, _ = interpolate(hypercolumn[None].to(dtype), p2d, pad=pad)
    hypercolumn_valid = visible & inside[0]
    levels_valid = torch.ones_like(hypercolumn_valid)
    feats, confs = [], []
    for fmap, cmap, stride in zip(features, confidences, STRIDES):
        p2d, visible = project(stride)
        values, inside, _ = interpolate(torch.cat([fmap, cmap])[None], p2d, pad=pad)
        levels_valid = levels_valid & visible & inside[0]
        feats.append(F.normalize(values[0, :, :-1], dim=-1))
        confs.append(values[0, :, -1])
    return SparseSamples(hypercolumn_valid, levels_valid, hc[0], tuple(feats), tuple(confs))


def select_points(
    samples: SparseSamples, point_set: PointSet = "ours"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The points a keyframe keeps for matching, and which of them the LM may use.

    Args:
        samples: :class:`SparseSamples` of N points.
        point_set: "ours" (the points valid in the hypercolumn and at every level) or
            "reference" (every point valid in the hypercolumn; the LM uses those of them valid
            at every level, docs/reference.md §4.2 steps 3-4).

    Returns:
        ``keep`` ``(N,)`` bool and ``lm_valid`` ``(K,)`` bool over the ``K`` kept points (all
        True for "ours"), to be passed on as the LM's point mask.
    """
    _check_choice("point_set", point_set, POINT_SETS)
    if point_set == "ours":
        keep = samples.valid
        return keep, torch.ones(int(keep.sum()), dtype=torch.bool, device=keep.device)
    keep = samples.hypercolumn_valid
    return keep, samples.levels_valid[keep]


def match_pixels(
    cell: torch.Tensor,
    map_size: tuple[int, int],
    image_size: tuple[int, int],
    pixel: MatchPixel = "center",
) -> torch.Tensor:
    """Image pixels of matched cells of the stride-4 hypercolumn (see the module docstring).

    Args:
        cell: ``(...)`` int64 flat cell indices, row-major over ``map_size``
            (``SparseToDenseMatches.cell``).
        map_size: ``(h, w)`` of the hypercolumn.
        image_size: ``(H, W)`` of the network input; ``h = H // 4`` and ``w = W // 4``.
        pixel: "center" (``4a + 1.5``, ours) or "reference" (``a r + r / 2``, ``r = (H / h,
            W / w)`` applied to ``(x, y)`` as the reference does; ``4a + 2`` when ``H`` and
            ``W`` are multiples of 4).

    Returns:
        ``(..., 2)`` float32 pixel coordinates (x, y) in the network input.
    """
    _check_choice("pixel", pixel, MATCH_PIXELS)
    (h, w), (H, W) = map_size, image_size
    if (h, w) != (H // HYPERCOLUMN_STRIDE, W // HYPERCOLUMN_STRIDE):
        raise ValueError(
            f"a {H}x{W} (HxW) image has a {H // HYPERCOLUMN_STRIDE}x{W // HYPERCOLUMN_STRIDE} "
            f"stride-{HYPERCOLUMN_STRIDE} map, got map size {h}x{w}"
        )
    index = torch.stack([cell % w, torch.div(cell, w, rounding_mode="floor")], dim=-1)
    if pixel == "center":
        offset = (HYPERCOLUMN_STRIDE - 1) / 2.0
        return (index * HYPERCOLUMN_STRIDE).float() + offset
    ratio = torch.tensor([H / h, W / w], dtype=torch.float64, device=cell.device)
    return (index.double() * ratio + ratio / 2).float()
