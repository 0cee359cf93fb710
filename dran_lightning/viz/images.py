"""Pure drawing functions for TensorBoard and the demo (OpenCV on uint8 arrays, no matplotlib).

Every function returns an RGB ``uint8`` array of shape ``(H, W, 3)`` (HWC), ready for
``SummaryWriter.add_image(tag, image, step, dataformats="HWC")`` or ``cv2.imwrite`` after
``cv2.cvtColor(image, cv2.COLOR_RGB2BGR)``. Inputs may be numpy arrays or torch tensors.
Pixel coordinates follow the library convention: (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

INLIER_RGB = (40, 220, 40)
OUTLIER_RGB = (230, 40, 40)
# One colour per pyramid level, indexed by level (0 = stride 1, 1 = stride 4, 2 = stride 16).
LEVEL_RGB = ((230, 60, 60), (60, 200, 60), (70, 110, 240))


def _numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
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
        array = _numpy(image)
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


def draw_matches(
    image_q: np.ndarray | torch.Tensor,
    image_ref: np.ndarray | torch.Tensor,
    p2d_q: np.ndarray | torch.Tensor,
    p2d_ref: np.ndarray | torch.Tensor,
    inliers: np.ndarray | torch.Tensor,
    max_lines: int = 150,
    gap: int = 4,
) -> np.ndarray:
    """Query (left) and reference (right) side by side with a line per match.

    Args:
        image_q, image_ref: images accepted by `to_uint8_image`.
        p2d_q: (N, 2) match positions in the query, pixels.
        p2d_ref: (N, 2) match positions in the reference, pixels.
        inliers: (N,) bool; inliers are drawn green, outliers red.
        max_lines: at most this many matches are drawn, evenly subsampled.
        gap: black columns between the two images.
    Returns:
        (max(Hq, Hr), Wq + gap + Wr, 3) uint8.
    """
    q, ref = to_uint8_image(image_q), to_uint8_image(image_ref)
    pq, pr = _numpy(p2d_q).reshape(-1, 2), _numpy(p2d_ref).reshape(-1, 2)
    inl = _numpy(inliers).reshape(-1).astype(bool)
    if not (len(pq) == len(pr) == len(inl)):
        raise ValueError(
            "matches need equal lengths; got "
            f"p2d_q {len(pq)}, p2d_ref {len(pr)}, inliers {len(inl)}"
        )
    canvas = hstack_images([q, ref], gap)
    keep = np.isfinite(pq).all(1) & np.isfinite(pr).all(1)
    index = np.flatnonzero(keep)
    if len(index) > max_lines:
        index = index[np.linspace(0, len(index) - 1, max_lines).round().astype(int)]
    offset = np.array([q.shape[1] + gap, 0.0])
    for i in index[np.argsort(inl[index])]:  # outliers first, inliers drawn on top
        colour = INLIER_RGB if inl[i] else OUTLIER_RGB
        a = tuple(int(v) for v in np.round(pq[i]))
        b = tuple(int(v) for v in np.round(pr[i] + offset))
        cv2.line(canvas, a, b, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, b, 2, colour, -1, cv2.LINE_AA)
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
    maps = [_numpy(f).astype(np.float64) for f in feature_maps]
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
    conf = _numpy(confidence)
    if conf.ndim == 3 and conf.shape[0] == 1:
        conf = conf[0]
    if conf.ndim != 2:
        raise ValueError(f"expected a confidence map (H, W) or (1, H, W); got {conf.shape}")
    if not vmax > vmin:
        raise ValueError(f"expected vmax > vmin; got vmin={vmin}, vmax={vmax}")
    grey = np.clip((np.nan_to_num(conf) - vmin) / (vmax - vmin), 0, 1)
    bgr = cv2.applyColorMap((grey * 255 + 0.5).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def draw_lm_trace(
    errors: Sequence[np.ndarray | torch.Tensor],
    levels: Sequence[int],
    size: tuple[int, int] = (300, 480),
    title: str = "reprojection error [px] per LM iteration",
) -> np.ndarray:
    """A log-scale line plot of the error per LM iteration, the levels one after the other.

    Args:
        errors: per level in the order they ran (e.g. levels 2, 1, 0), each (T_l,): the error
            before the first iteration and after each one.
        levels: the level index of each entry (0 = stride 1), for the colours and labels.
        size: (height, width) of the image.
        title: drawn at the top.
    Returns:
        (height, width, 3) uint8 RGB.
    """
    series = [_numpy(e).reshape(-1).astype(np.float64) for e in errors]
    if len(series) != len(levels) or not series or any(len(s) == 0 for s in series):
        raise ValueError(
            f"expected one non-empty error series per level; got {len(series)} series "
            f"for levels {list(levels)}"
        )
    height, width = size
    image = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 52, 10, 24, 28
    finite = np.concatenate([s[np.isfinite(s) & (s > 0)] for s in series])
    finite = finite if len(finite) else np.array([1.0])
    lo = np.floor(np.log10(max(finite.min(), 1e-3)))
    hi = max(np.ceil(np.log10(max(finite.max(), 1e-3))), lo + 1)
    total = sum(len(s) for s in series)

    def to_px(i: float, value: float) -> tuple[int, int]:
        x = left + (width - left - right) * i / max(total - 1, 1)
        logv = np.log10(min(max(value, 10.0**lo), 10.0**hi))
        y = top + (height - top - bottom) * (hi - logv) / (hi - lo)
        return round(x), round(y)

    font = cv2.FONT_HERSHEY_SIMPLEX
    for decade in range(int(lo), int(hi) + 1):
        _, y = to_px(0, 10.0**decade)
        cv2.line(image, (left, y), (width - right, y), (220, 220, 220), 1)
        cv2.putText(image, f"1e{decade}", (4, y + 4), font, 0.35, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (90, 90, 90), 1)
    start = 0
    for level, s in zip(levels, series):
        colour = LEVEL_RGB[level % len(LEVEL_RGB)]
        points = [to_px(start + i, v) for i, v in enumerate(s) if np.isfinite(v)]
        if len(points) > 1:
            cv2.polylines(image, [np.array(points, np.int32)], False, colour, 2, cv2.LINE_AA)
        for p in points:
            cv2.circle(image, p, 2, colour, -1, cv2.LINE_AA)
        x0, _ = to_px(start, 1.0)
        if start > 0:
            cv2.line(image, (x0, top), (x0, height - bottom), (180, 180, 180), 1)
        label = f"level {level}: {s[0]:.3g} -> {s[-1]:.3g}"
        cv2.putText(image, label, (x0 + 3, height - 10), font, 0.32, colour, 1, cv2.LINE_AA)
        start += len(s)
    cv2.putText(image, title, (left, 15), font, 0.4, (30, 30, 30), 1, cv2.LINE_AA)
    return image
