"""Image files: OpenCV decoding to RGB float32 in [0, 1], resizing, and writing.

Arrays are HWC numpy arrays: ``(H, W, 3)`` RGB (or ``(H, W)`` for grayscale), float32 in [0, 1].

EXIF orientation is ignored: pixels are read as stored, for map keyframes and queries alike,
as COLMAP reads them, so that an image's size and intrinsics (the COLMAP model's camera, a query
list's ``W H params``) refer to the same pixels. A JPEG whose EXIF says it is rotated or flipped
is reported once per folder (a warning); rotate the files themselves to change how they are seen.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger(__name__)

#: File suffixes of the image formats looked for in image folders (OpenCV decodes them all).
IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".pgm", ".png", ".ppm", ".tif", ".tiff", ".webp")

_INTERPOLATIONS = {
    "nearest": cv2.INTER_NEAREST,
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "area": cv2.INTER_AREA,
}


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image file as float32 in [0, 1].

    Args:
        path: image file (any format OpenCV decodes; 8- and 16-bit depths are normalised).
        grayscale: return a single luminance channel instead of RGB.

    Returns:
        ``(H, W, 3)`` RGB, or ``(H, W)`` when ``grayscale``; float32 in [0, 1].

    Raises:
        FileNotFoundError: ``path`` does not exist or is not a file.
        ValueError: the file exists but cannot be decoded (empty, corrupt, not an image).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    flags = cv2.IMREAD_ANYDEPTH | (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    # np.fromfile + imdecode also handles non-ASCII paths, which cv2.imread does not everywhere.
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise ValueError(f"cannot decode image file {path} ({data.size} bytes): empty or corrupt")
    orientation = exif_orientation(data.tobytes()[:_EXIF_SCAN])
    if orientation not in (None, 1):
        _report_orientation(path, orientation)
    if not grayscale:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if np.issubdtype(image.dtype, np.integer):
        return image.astype(np.float32) / np.float32(np.iinfo(image.dtype).max)
    return np.clip(image.astype(np.float32), 0.0, 1.0)


_EXIF_SCAN = 1 << 17  # JPEG metadata segments precede the image data


def _jpeg_segments(data: bytes) -> Iterator[tuple[int, bytes]]:
    """``(marker, payload)`` of the segments of JPEG bytes before the image data (none for
    other formats; a truncated header ends the walk)."""
    if data[:2] != b"\xff\xd8":
        return
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker, length = data[pos + 1], struct.unpack_from(">H", data, pos + 2)[0]
        if marker == 0xDA:  # start of scan: no metadata after it
            return
        yield marker, data[pos + 4 : pos + 2 + length]
        pos += 2 + length


def exif_orientation(data: bytes) -> int | None:
    """The EXIF orientation (1-8) of JPEG bytes, None without one (or for other formats)."""
    for marker, segment in _jpeg_segments(data):
        if marker == 0xE1 and segment[:6] == b"Exif\0\0":
            return _tiff_orientation(segment[6:])
    return None


#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic), which hold the size.
_JPEG_FRAMES = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file, from its header for JPEG and PNG (no decoding),
    else by decoding it.

    Raises:
        FileNotFoundError: no such file. ValueError: it cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(_EXIF_SCAN)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        width, height = struct.unpack_from(">II", head, 16)
        return int(width), int(height)
    for marker, segment in _jpeg_segments(head):
        if marker in _JPEG_FRAMES and len(segment) >= 5:
            height, width = struct.unpack_from(">HH", segment, 1)
            return int(width), int(height)
    image = read_image(path, grayscale=True)
    return image.shape[1], image.shape[0]


def _tiff_orientation(tiff: bytes) -> int | None:
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None or len(tiff) < 8:
        return None
    ifd = struct.unpack_from(order + "I", tiff, 4)[0]
    if ifd + 2 > len(tiff):
        return None
    for i in range(struct.unpack_from(order + "H", tiff, ifd)[0]):
        entry = ifd + 2 + 12 * i
        if entry + 12 > len(tiff):
            return None
        tag, kind = struct.unpack_from(order + "HH", tiff, entry)
        if tag == 0x0112 and kind == 3:
            return struct.unpack_from(order + "H", tiff, entry + 8)[0]
    return None


_REPORTED: set[Path] = set()  # folders whose EXIF orientations were reported


def _report_orientation(path: Path, orientation: int) -> None:
    if path.parent in _REPORTED:
        return
    _REPORTED.add(path.parent)
    logger.warning(
        "%s has EXIF orientation %d: its pixels are used as stored, as COLMAP does (EXIF "
        "orientations are ignored; reported once per folder)",
        path,
        orientation,
    )


def resize_image(
    image: np.ndarray,
    size: tuple[int, int] | None = None,
    scale: float | tuple[float, float] | None = None,
    interpolation: str = "area",
) -> np.ndarray:
    """Resize an HWC (or HW) image to ``size=(width, height)`` or by ``scale`` (sx, sy).

    Exactly one of ``size`` and ``scale`` is given. With ``scale`` the new size is
    ``round(W * sx), round(H * sy)``; the effective per-axis scale is ``new / old`` (callers that
    rescale intrinsics should use that ratio, as ``Camera.scale`` does).

    Args:
        image: ``(H, W, C)`` or ``(H, W)`` array.
        size: target ``(width, height)`` in pixels.
        scale: a factor or a ``(sx, sy)`` pair, > 0.
        interpolation: one of "nearest", "linear", "cubic", "area" (area is best for shrinking).

    Returns:
        The resized array, same dtype and channel count.
    """
    if image.ndim not in (2, 3):
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    if (size is None) == (scale is None):
        raise ValueError(f"give exactly one of size and scale, got size={size}, scale={scale}")
    if interpolation not in _INTERPOLATIONS:
        raise ValueError(
            f"interpolation must be one of {sorted(_INTERPOLATIONS)}, got {interpolation!r}"
        )
    h, w = image.shape[:2]
    if size is None:
        sx, sy = (scale, scale) if np.isscalar(scale) else scale
        if sx <= 0 or sy <= 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        size = (max(1, round(w * sx)), max(1, round(h * sy)))
    new_w, new_h = int(size[0]), int(size[1])
    if new_w <= 0 or new_h <= 0:
        raise ValueError(f"size must be positive (width, height), got {size}")
    if (new_w, new_h) == (w, h):
        return image.copy()
    resized = cv2.resize(image, (new_w, new_h), interpolation=_INTERPOLATIONS[interpolation])
    if image.ndim == 3 and resized.ndim == 2:  # OpenCV drops a singleton channel axis
        resized = resized[..., None]
    return resized


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB ``(H, W, 3)`` or grayscale ``(H, W)`` image; float in [0, 1] or uint8.

    The format follows the file suffix (PNG is lossless). Parent folders are created.
    """
    path = Path(path)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {image.shape}")
    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise ValueError(f"OpenCV cannot encode an image with suffix {path.suffix!r}: {path}")
    encoded.tofile(str(path))
