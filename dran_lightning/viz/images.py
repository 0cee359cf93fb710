"""Images as arrays for the pictures: layouts, feature maps as RGB, confidence heat maps.

Every function returns an RGB ``uint8`` array of shape ``(H, W, 3)`` (HWC), ready for
``SummaryWriter.add_image(tag, image, step, dataformats="HWC")``, ``imshow`` or
:func:`dran_lightning.io.images.write_image`. Inputs may be numpy arrays or torch tensors. These
need OpenCV and numpy only (no matplotlib).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch


def to_numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
    """A tensor (any device, detached, float) or array-like as a numpy array."""
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    return np.asarray(x)


def to_uint8_image(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """An image as RGB uint8 HWC.

    Args:
        image: (3, H, W) or (H, W, 3) float in [0, 1], (H, W, 3) uint8, or (H, W) grey.
    Returns:
        (H, W, 3) uint8, contiguous.
    """
    if isinstance(image, torch.Tensor) and image.dtype == torch.uint8:
        array = image.detach().cpu().numpy()
    else:
        array = to_numpy(image)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=-1)
    if array.ndim != 3:
        raise ValueError(f"expected an image of shape (3, H, W) or (H, W, 3); got {array.shape}")
    if array.shape[0] in (1, 3) and array.shape[-1] not in (1, 3):
        array = np.transpose(array, (1, 2, 0))
    if array.shape[-1] == 1:
        array = np.repeat(array, 3, axis=-1)
    if array.shape[-1] != 3:
        raise ValueError(f"expected 1 or 3 colour channels; got image of shape {array.shape}")
    if array.dtype != np.uint8:
        array = np.clip(np.nan_to_num(array) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(array)


def hstack_images(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images side by side, top-aligned, on a black canvas.

    Args:
        images: RGB uint8 arrays (H_i, W_i, 3).
        gap: black columns between two images.
    Returns:
        (max H_i, sum W_i + gap * (n - 1), 3) uint8.
    """
    if not images:
        raise ValueError("hstack_images needs at least one image")
    height = max(im.shape[0] for im in images)
    width = sum(im.shape[1] for im in images) + gap * (len(images) - 1)
    canvas = np.zeros((height, width, 3), np.uint8)
    x = 0
    for im in images:
        canvas[: im.shape[0], x : x + im.shape[1]] = im
        x += im.shape[1] + gap
    return canvas


def features_to_rgb(
    feature_maps: Sequence[np.ndarray | torch.Tensor], max_samples: int = 20000
) -> list[np.ndarray]:
    """Project feature maps that share channels to RGB with one PCA (so colours compare).

    The first three principal components over channels, fitted jointly on the pixels of all
    maps (e.g. the query's and the reference's map of one level), are scaled to [0, 255] with the
    1st and 99th percentiles.

    Args:
        feature_maps: (C, H_i, W_i) each, same C.
        max_samples: pixels used to fit the PCA (evenly subsampled).
    Returns:
        list of (H_i, W_i, 3) uint8.
    """
    maps = [to_numpy(f).astype(np.float64) for f in feature_maps]
    if not maps or any(m.ndim != 3 or m.shape[0] != maps[0].shape[0] for m in maps):
        raise ValueError(
            f"expected feature maps (C, H, W) with the same C; got {[m.shape for m in maps]}"
        )
    pixels = [m.reshape(m.shape[0], -1).T for m in maps]
    stacked = np.concatenate(pixels)
    sample = stacked[np.linspace(0, len(stacked) - 1, min(max_samples, len(stacked))).astype(int)]
    mean = sample.mean(0)
    _, _, vt = np.linalg.svd(sample - mean, full_matrices=False)
    basis = np.zeros((maps[0].shape[0], 3))
    basis[:, : min(3, vt.shape[0])] = vt[:3].T
    projected = [(p - mean) @ basis for p in pixels]
    allp = np.concatenate(projected)
    low, high = np.percentile(allp, 1, axis=0), np.percentile(allp, 99, axis=0)
    scale = np.where(high - low > 1e-12, high - low, 1.0)
    out = []
    for m, p in zip(maps, projected):
        rgb = np.clip((p - low) / scale, 0.0, 1.0).reshape(m.shape[1], m.shape[2], 3)
        out.append(to_uint8_image(rgb))
    return out


def confidence_to_heatmap(
    confidence: np.ndarray | torch.Tensor, vmin: float = 0.0, vmax: float = 1.0
) -> np.ndarray:
    """A confidence map as a viridis heat map (dark = low, yellow = high).

    Args:
        confidence: (H, W) or (1, H, W), values mapped linearly from [vmin, vmax].
    Returns:
        (H, W, 3) uint8 RGB.
    """
    conf = to_numpy(confidence)
    if conf.ndim == 3 and conf.shape[0] == 1:
        conf = conf[0]
    if conf.ndim != 2:
        raise ValueError(f"expected a confidence map (H, W) or (1, H, W); got {conf.shape}")
    if not vmax > vmin:
        raise ValueError(f"expected vmax > vmin; got vmin={vmin}, vmax={vmax}")
    grey = np.clip((np.nan_to_num(conf) - vmin) / (vmax - vmin), 0, 1)
    bgr = cv2.applyColorMap((grey * 255 + 0.5).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
