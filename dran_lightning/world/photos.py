"""Real photographs as surface textures of the procedural world.

A `PhotoBank` holds square crops ("tiles") of photographs with their mipmaps, built once per
process and source (`photo_bank` is cached). `assign_photos` gives a fraction of a scene's
surfaces a tile, a scale (metres per texel) and an offset; `render.shade` then samples the tile
(trilinear over the mipmap levels chosen by the pixel footprint, so distant or grazing surfaces do
not alias and stay consistent across views) instead of evaluating the procedural material; on a
facade the photograph is the wall between its procedural windows, shop fronts and signs, so that
what shines at night is there by day. The geometry is untouched: depth, surfaces and poses stay
exact.

Sources, in this order, each in sorted file order (the same files give the same bank):

1. the staged real image sets under ``photo_root`` (a folder with one sub-folder per set, such
   as the staged ``../shared/data``; no default), every ``*.jpg`` / ``*.png`` of its sub-folders
   except the sets in
   `BENCHMARK_SETS`: ``benchmarks/bench_real.py`` localizes those sets' images, so none of their
   pixels (queries or map images) reaches training and the benchmark stays a test on unseen
   places. With the staged data that leaves the Sacre-Coeur photos and the ScanNet frames.
2. the photographs scikit-image ships inside its wheel (`SKIMAGE_PHOTOS`; nothing is
   downloaded), when scikit-image is installed (the ``textures`` extra).

Without ``photo_root`` the bank holds the scikit-image photos only, with a warning; a
``photo_root`` that is not a folder is an error; with neither source the bank is empty, with a
warning, and the scenes keep their procedural textures.

Texel convention: a surface point ``(a, b)`` (metres, `scene`) has texel coordinates
``col = a / scale + offset_col``, ``row = offset_row - b / scale``, so photographs stand upright on
walls (``b`` points up); texel ``i`` spans ``[i, i + 1)``. Each tile is scaled to bring its mean
brightness into [0.3, 0.65] (highlights clip; a dark indoor frame would otherwise paint a surface
black).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dran_lightning.io.images import read_image

from .scene import Scene
from .textures import hash2

# every set benchmarks/bench_real.py can evaluate on (its SETS; a test keeps the two in step)
BENCHMARK_SETS = frozenset(
    {
        "middlebury_temple_ring",
        "strecha_fountain_p11",
        "strecha_herzjesu_p8",
        "tum_fr3_long_office",
        "kitti06_frames",
    }
)
# photographs bundled in scikit-image's wheel (skimage.data loads them without a download)
SKIMAGE_PHOTOS = (
    "astronaut",
    "brick",
    "camera",
    "cell",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
    "stereo_motorcycle",
    "text",
)
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class PhotoBank:
    """Tiles of photographs and their mipmaps.

    Attributes:
        levels: mipmap levels, finest first: ``levels[l]`` is ``(T, S / 2**l, S / 2**l, 3)``
            uint8 RGB, down to 1 x 1 texel.
        names: the source of each tile (``set/file`` or ``skimage:name``), (T,).
    """

    levels: tuple[np.ndarray, ...]
    names: tuple[str, ...]

    @property
    def num_tiles(self) -> int:
        return len(self.names)

    @property
    def tile_size(self) -> int:
        return self.levels[0].shape[1]

    def sample(
        self, tile: np.ndarray, col: np.ndarray, row: np.ndarray, texels_per_pixel: np.ndarray
    ) -> np.ndarray:
        """Trilinear lookup of colours (N, 3) float32 in [0, 1] inside tiles (clamped at their
        edges).

        Args:
            tile: (N,) tile indices.
            col, row: (N,) level-0 texel coordinates in [0, S] (texel ``i`` spans ``[i, i + 1)``).
            texels_per_pixel: (N,) level-0 texels covered by one image pixel; it picks the
                mipmap levels (level ``log2`` of it, blended between the two nearest).
        """
        top = len(self.levels) - 1
        lod = np.clip(np.log2(np.maximum(texels_per_pixel, 1.0)), 0, top)
        base = np.floor(lod).astype(np.int64)
        weight = (lod - base).astype(np.float32)
        out = np.zeros((len(tile), 3), np.float32)
        for level in range(int(base.max(initial=0)) + 2):
            w = np.where(base == level, 1 - weight, 0) + np.where(
                np.minimum(base + 1, top) == level, weight, 0
            )
            sel = np.flatnonzero(w > 0)
            if sel.size:
                colours = self._bilinear(level, tile[sel], col[sel], row[sel])
                out[sel] += w[sel, None].astype(np.float32) * colours
        return out

    def _bilinear(self, level: int, tile, col, row) -> np.ndarray:
        texels = self.levels[level]
        n = texels.shape[1]
        x = np.asarray(col, np.float64) / 2**level - 0.5  # centre of texel i at i + 0.5
        y = np.asarray(row, np.float64) / 2**level - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        xa, xb = np.clip(x0, 0, n - 1), np.clip(x0 + 1, 0, n - 1)
        ya, yb = np.clip(y0, 0, n - 1), np.clip(y0 + 1, 0, n - 1)
        top = texels[tile, ya, xa] * (1 - fx) + texels[tile, ya, xb] * fx
        bottom = texels[tile, yb, xa] * (1 - fx) + texels[tile, yb, xb] * fx
        return (top * (1 - fy) + bottom * fy) * np.float32(1 / 255)


def mipmaps(tiles: np.ndarray) -> tuple[np.ndarray, ...]:
    """Levels of ``tiles (T, S, S, 3)`` uint8, S a power of two: each the 2 x 2 box mean of the
    previous one (rounded), down to 1 x 1."""
    levels = [tiles]
    while levels[-1].shape[1] > 1:
        t = levels[-1].astype(np.float32)
        mean = (t[:, 0::2, 0::2] + t[:, 1::2, 0::2] + t[:, 0::2, 1::2] + t[:, 1::2, 1::2]) / 4
        levels.append(np.round(mean).astype(np.uint8))
    return tuple(levels)


def crop_tiles(image: np.ndarray, size: int) -> list[np.ndarray]:
    """Square ``size`` crops (uint8 RGB) of an (H, W, 3) float image in [0, 1] at two scales:
    its shorter side resized to ``size`` and, when the photo is large enough, to ``2 size``;
    at each scale a centred grid of non-overlapping crops, each brightness-normalised (module
    docstring)."""
    height, width = image.shape[:2]
    crops = []
    for factor in (1, 2):
        side = factor * size
        if factor > 1 and min(height, width) < side:
            break
        s = side / min(height, width)
        new_w, new_h = max(size, round(width * s)), max(size, round(height * s))
        scaled = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        nx, ny = new_w // size, new_h // size
        x0, y0 = (new_w - nx * size) // 2, (new_h - ny * size) // 2
        for j in range(ny):
            for i in range(nx):
                top, left = y0 + j * size, x0 + i * size
                window = scaled[top : top + size, left : left + size]
                mean = max(float(window.mean()), 1e-3)
                window = window * (np.clip(mean, 0.3, 0.65) / mean)
                crops.append(np.round(np.clip(window, 0, 1) * 255).astype(np.uint8))
    return crops


def _staged_photos(root: Path) -> list[tuple[str, Path]]:
    photos = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        if folder.name in BENCHMARK_SETS:
            continue
        for path in sorted(folder.rglob("*")):
            if path.suffix.lower() in PHOTO_SUFFIXES and path.is_file():
                photos.append((f"{folder.name}/{path.relative_to(folder)}", path))
    return photos


def _skimage_photos() -> list[tuple[str, np.ndarray]]:
    try:
        import skimage.data
    except ImportError:
        return []
    photos = []
    for name in SKIMAGE_PHOTOS:
        image = getattr(skimage.data, name)()
        image = image[0] if isinstance(image, tuple) else image  # stereo pairs: the left view
        image = np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., :3]
        photos.append((f"skimage:{name}", image.astype(np.float32) / 255))
    return photos


@lru_cache(maxsize=4)
def photo_bank(photo_root: str | None = None, tile_size: int = 256) -> PhotoBank:
    """The bank of the sources of the module docstring, built once per process and arguments.

    Args:
        photo_root: folder of image sets (one sub-folder per set); None = none.
        tile_size: tile side in texels, a power of two >= 8.
    """
    if tile_size < 8 or tile_size & (tile_size - 1):
        raise ValueError(f"tile_size must be a power of two >= 8, got {tile_size}")
    root = Path(photo_root) if photo_root is not None else None
    if root is not None and not root.is_dir():
        raise ValueError(
            f"photo_root {str(root)!r} is not a folder; expected one sub-folder of photographs per "
            "image set, such as the staged ../shared/data (see docs/usage.md, Data)"
        )
    names, tiles = [], []
    if root is not None:
        for name, path in _staged_photos(root):
            crops = crop_tiles(read_image(path), tile_size)
            names += [name] * len(crops)
            tiles += crops
    skimage_photos = _skimage_photos()
    for name, image in skimage_photos:
        crops = crop_tiles(image, tile_size)
        names += [name] * len(crops)
        tiles += crops
    if root is None or not tiles:
        where = (
            "no photo_root given (a folder of image sets, e.g. ../shared/data)"
            if root is None
            else f"no photo in {root}"
        )
        if tiles:
            what = "using the scikit-image photos only"
        else:
            what = "scikit-image is not installed either: the scenes keep procedural textures"
        warnings.warn(f"photo textures: {where}; {what}", stacklevel=2)
    if not tiles:
        empty = np.zeros((0, tile_size, tile_size, 3), np.uint8)
        return PhotoBank(mipmaps(empty), ())
    return PhotoBank(mipmaps(np.stack(tiles)), tuple(names))


@dataclass(frozen=True)
class PhotoLayer:
    """Photo textures of a scene's quads: ``seed (M,)`` int64 seed of the tile choice or -1
    (procedural), ``scale (M,)`` metres per texel, ``offset (M, 2)`` texel offsets (col, row).

    A surface is cut into squares of one tile each (`PhotoBank.tile_size` texels); the tile of a
    square is a hash of its indices and the seed, so no photograph repeats mirrored or tiled.
    """

    bank: PhotoBank
    seed: np.ndarray
    scale: np.ndarray
    offset: np.ndarray

    def sample(self, quad: np.ndarray, a: np.ndarray, b: np.ndarray, footprint: np.ndarray):
        """Albedo (N, 3) of quads ``quad (N,)`` at texture coordinates ``a, b (N,)`` (metres)
        seen with ``footprint (N,)`` metres per pixel."""
        scale, size = self.scale[quad], self.bank.tile_size
        col = a / scale + self.offset[quad, 0]
        row = self.offset[quad, 1] - b / scale
        cell_col, cell_row = np.floor(col / size), np.floor(row / size)
        pick = hash2(cell_col, cell_row, self.seed[quad].astype(np.uint32))
        tile = np.minimum((pick * self.bank.num_tiles).astype(np.int64), self.bank.num_tiles - 1)
        in_col, in_row = col - cell_col * size, row - cell_row * size
        return self.bank.sample(tile, in_col, in_row, footprint / scale)


def assign_photos(
    scene: Scene,
    bank: PhotoBank,
    fraction: float = 0.75,
    scale_range: tuple[float, float] = (0.01, 0.04),
) -> Scene:
    """``scene`` with photo textures on about ``fraction`` of its surfaces.

    Quads that share a seed (the faces of one box) share the draw, so a building keeps its
    photographs around its corners. Draws come from a generator seeded by the scene seed only:
    the same scene and bank give the same textures in every process.

    Args:
        fraction: probability of photos per surface (0 keeps the procedural textures).
        scale_range: metres per texel, drawn log-uniformly (a 256-texel tile spans 2.5-10 m).
    """
    if not 0 <= fraction <= 1:
        raise ValueError(f"photo fraction must be in [0, 1], got {fraction}")
    lo, hi = scale_range
    if not 0 < lo <= hi:
        raise ValueError(f"scale_range must be 0 < lo <= hi, got {scale_range}")
    seeds, inverse = np.unique(scene.seeds, return_inverse=True)
    rng = np.random.default_rng([scene.seed, 0x50484F54])  # "PHOT"
    use = (rng.random(len(seeds)) < fraction) & (bank.num_tiles > 0)
    tile_seed = rng.integers(0, 2**31, len(seeds))
    scale = np.exp(rng.uniform(np.log(lo), np.log(hi), len(seeds)))
    offset = rng.uniform(0, bank.tile_size, (len(seeds), 2))
    layer = PhotoLayer(
        bank,
        np.where(use, tile_seed, -1)[inverse],
        scale[inverse].astype(np.float32),
        offset[inverse],
    )
    return replace(scene, photos=layer)
