"""Procedural surface textures evaluated in each surface's own metric 2D coordinates.

Every function takes flat per-pixel arrays: ``a, b`` (N,) surface coordinates in metres (``a`` along
the surface's u axis, ``b`` along v), ``seed`` (N,) uint32 per-surface seeds, ``colors`` (N, 3, 3)
per-surface palettes, ``params`` (N, 4) per-surface scalars and ``footprint`` (N,) the size of a
pixel on the surface in metres. Frequencies finer than the pixel footprint fade to their mean
(a cheap band limit), so distant or grazing surfaces do not alias and stay consistent across views.
Materials return ``albedo`` (N, 3) in [0, 1] and ``emission`` (N, 3) (light sources: lit windows,
signs; used by the night condition).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

_U = np.uint32


class Material(IntEnum):
    """Material kinds of the scene surfaces."""

    FACADE = 0
    GROUND = 1
    WALL = 2
    FLOOR = 3
    OBJECT = 4


def _as_u32(x) -> np.ndarray:
    """Integer lattice coordinates (float or int arrays) as wrapped uint32 without extra copies."""
    x = np.asarray(x)
    if x.dtype != np.int32:
        x = x.astype(np.int32)
    return x.view(_U)


def hash2(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to floats in [0, 1). Shapes broadcast."""
    h = _as_u32(ix) * _U(0x8DA6B343)
    h ^= _as_u32(iy) * _U(0xD8163841)
    h ^= np.asarray(seed, dtype=_U) * _U(0xCB1AB31F)
    h ^= h >> _U(15)
    h *= _U(0x2C1B3C6D)
    h ^= h >> _U(12)
    h *= _U(0x297A2D39)
    h ^= h >> _U(15)
    h >>= _U(8)
    return h.astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] on the unit lattice (equal to `hash2` at lattice points),
    (N,) -> (N,)."""
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    ix, iy = x0.astype(np.int32), y0.astype(np.int32)
    v00, v10 = hash2(ix, iy, seed), hash2(ix + 1, iy, seed)
    v01, v11 = hash2(ix, iy + 1, seed), hash2(ix + 1, iy + 1, seed)
    top = v00 + (v10 - v00) * fx
    bottom = v01 + (v11 - v01) * fx
    return top + (bottom - top) * fy


def band_limit(frequency: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Weight in [0, 1] of a pattern of ``frequency`` cycles/m seen with a ``footprint`` m/pixel."""
    cycles_per_pixel = frequency * footprint
    return np.clip(2.0 - 4.0 * cycles_per_pixel, 0.0, 1.0).astype(np.float32)


def fbm(a, b, seed, footprint, base_frequency: float, octaves: int = 5, gain: float = 0.5):
    """Band-limited fractal value noise in [0, 1] (mean 0.5), (N,) -> (N,)."""
    total = np.zeros_like(a, dtype=np.float32)
    norm = 0.0
    amplitude, frequency = 1.0, base_frequency
    for octave in range(octaves):
        weight = band_limit(frequency, footprint)
        if weight.any():
            noise = value_noise(a * frequency + 17.3 * octave, b * frequency - 9.1 * octave, seed)
            total += amplitude * (0.5 + weight * (noise - 0.5))
        else:
            total += amplitude * 0.5
        norm += amplitude
        amplitude *= gain
        frequency *= 2.0
    return total / norm


def _edge(distance: np.ndarray, width: np.ndarray | float, footprint: np.ndarray) -> np.ndarray:
    """Anti-aliased step: 1 where ``distance`` < ``width`` (inside a line of that half-width)."""
    return np.clip(0.5 + (width - distance) / np.maximum(footprint, 1e-6), 0.0, 1.0)


def _mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    return c0 + (c1 - c0) * t[:, None]


def _grid(a, b, size_a, size_b, seed, offset_rows: bool = False):
    """Cell indices, in-cell coordinates in [0, 1) and a per-cell hash of a (staggered) grid."""
    row = np.floor(b / size_b)
    shift = (row % 2) * 0.5 if offset_rows else 0.0
    col = np.floor(a / size_a + shift)
    u = a / size_a + shift - col
    v = b / size_b - row
    return col, row, u, v, hash2(col, row, seed)


def _bricks(a, b, seed, colors, footprint):
    size_a, size_b = 0.24, 0.075
    col, row, u, v, h = _grid(a, b, size_a, size_b, seed, offset_rows=True)
    mortar_dist = np.minimum(np.minimum(u, 1.0 - u) * size_a, np.minimum(v, 1.0 - v) * size_b)
    mortar = _edge(mortar_dist, 0.006, footprint) * band_limit(1.0 / 0.012, footprint)
    brick = _mix(colors[:, 0], colors[:, 1], h) * (0.8 + 0.4 * hash2(col, row, seed + 7))[:, None]
    brick *= (0.85 + 0.3 * fbm(a, b, seed + 3, footprint, 8.0, 3))[:, None]
    return _mix(brick, np.full_like(brick, 0.75), mortar)


def _plaster(a, b, seed, colors, footprint):
    stain = fbm(a, b, seed + 11, footprint, 0.6, 6, gain=0.6)
    grain = fbm(a, b, seed + 13, footprint, 6.0, 4, gain=0.7)
    base = _mix(colors[:, 0], colors[:, 1], np.clip(2.5 * stain - 0.75, 0.0, 1.0))
    return base * (0.45 + 1.1 * grain)[:, None]


def facade(a, b, seed, colors, params, footprint, wall=None):
    """Building facade: bricks or plaster, windows on a per-building grid, ground-floor shops with
    sign bands of "lettering" and posters. Costly patterns are evaluated only where they appear.

    params: [window spacing (m), storey height (m), lit-window fraction, brick flag].
    wall: (N, 3) albedo of the wall between the windows, shops and signs (a photograph), instead
        of the bricks or plaster.
    """
    spacing, storey, lit_fraction, brick_flag = params.T
    albedo = np.empty((a.shape[0], 3), np.float32)
    emission = np.zeros_like(albedo)
    if wall is not None:
        albedo[:] = wall
    for mask, fn in ((brick_flag > 0.5, _bricks), (brick_flag <= 0.5, _plaster)):
        if wall is None and mask.any():
            albedo[mask] = fn(a[mask], b[mask], seed[mask], colors[mask], footprint[mask])
    _windows(albedo, emission, a, b, seed, colors, footprint, spacing, storey, lit_fraction)
    _ground_floor(albedo, emission, a, b, seed, footprint)
    # grime near the ground
    near = np.flatnonzero(b < 4.0)
    dirt = fbm(a[near], b[near], seed[near] + 53, footprint[near], 2.0, 4)
    albedo[near] *= np.clip(1.0 - 0.25 * np.exp(-b[near] / 0.8) * dirt, 0, 1)[:, None]
    return albedo, emission


def _windows(albedo, emission, a, b, seed, colors, footprint, spacing, storey, lit_fraction):
    """Paint the windows of the upper storeys into ``albedo`` and ``emission`` (N, 3), in place:
    frames in the third colour, panes of glass, some lit."""
    col, row, u, v, h = _grid(a, b, spacing, storey, seed + 101)
    half_w = 0.22 + 0.12 * hash2(col, np.zeros_like(col), seed + 5)  # same width per column
    half_h = 0.25 + 0.08 * hash2(row, np.zeros_like(row), seed + 6)
    du, dv = np.abs(u - 0.5), np.abs(v - 0.55)
    present = (h < 0.85) & (row >= 1) & (du < half_w + 0.04) & (dv < half_h + 0.05)
    inside = present & (du < half_w) & (dv < half_h)
    mullion = inside & (np.minimum(du, dv) * spacing < 0.02)  # splits a window into panes
    albedo[present & ~inside | mullion] = colors[present & ~inside | mullion, 2]
    glass = np.flatnonzero(inside & ~mullion)
    noise = fbm(a[glass], b[glass], seed[glass] + 17, footprint[glass], 3.0, 3)
    albedo[glass] = _glass(noise)
    lit = hash2(col[glass], row[glass], seed[glass] + 23) < lit_fraction[glass]
    warmth = hash2(col[glass], row[glass], seed[glass] + 29)[lit]
    warm = np.stack([np.ones_like(warmth), 0.75 + 0.2 * warmth, 0.45 + 0.4 * warmth], 1)
    emission[glass[lit]] = warm * (0.6 + 0.4 * noise[lit])[:, None]


def _ground_floor(albedo, emission, a, b, seed, footprint):
    """Paint the ground floor into ``albedo`` and ``emission`` (N, 3), in place: posters, shop
    windows under sign bands (lit at night for some shops)."""
    low = np.flatnonzero(b < 3.1)
    a_l, b_l, seed_l = a[low], b[low], seed[low]
    street = low[b_l < 2.4]
    albedo[street] = _posters(
        a[street], b[street], seed[street], albedo[street], footprint[street], 1.3, 0.4
    )
    shop_col = np.floor(a_l / 4.0)
    shop_hash = hash2(shop_col, np.full_like(shop_col, 3.0), seed_l + 31)
    rgb = np.stack([hash2(shop_col, shop_col, seed_l + k) for k in (41, 43, 47)], 1)
    sign = (b_l > 2.5) & (shop_hash < 0.7)
    letters = hash2(np.floor(a_l / 0.12), np.floor((b_l - 2.5) / 0.2), seed_l + 37) < 0.45
    rgb = np.where((letters & (np.abs(b_l - 2.8) < 0.12))[:, None], 1.0 - rgb, rgb)
    albedo[low[sign]] = rgb[sign]
    emission[low[sign]] = 0.5 * rgb[sign] * (shop_hash[sign] < 0.4)[:, None]
    shop = (b_l > 0.3) & (b_l < 2.3) & (np.abs((a_l / 4.0) % 1.0 - 0.5) < 0.35) & (shop_hash < 0.7)
    k = low[shop]
    noise = fbm(a[k], b[k], seed[k] + 17, footprint[k], 3.0, 3)
    albedo[k] = 0.8 * _glass(noise)
    emission[k] = (0.6 * noise * (shop_hash[shop] < 0.5))[:, None] * rgb[shop]


def _glass(noise: np.ndarray) -> np.ndarray:
    """Dark bluish glass with reflections, (N,) noise in [0, 1] -> (N, 3)."""
    return np.stack([0.10 + 0.25 * noise, 0.13 + 0.25 * noise, 0.18 + 0.3 * noise], 1)


def ground(a, b, seed, colors, params, footprint):
    """Street ground: asphalt road along u with markings, paved sidewalks beyond ``params[0]``."""
    half_width = params[:, 0]
    grain = fbm(a, b, seed, footprint, 4.0, 6, gain=0.7)
    patches = fbm(a, b, seed + 5, footprint, 0.3, 4)
    asphalt = colors[:, 0] * (0.3 + 1.0 * grain + 0.5 * (patches - 0.5))[:, None]
    dash = ((a / 3.0) % 1.0) < 0.5
    centre = _edge(np.abs(b), 0.07, footprint) * dash
    crossing = (hash2(np.floor(a / 12.0), np.zeros_like(a), seed + 9) < 0.35) & (
        np.abs(b) < half_width
    )
    stripes = crossing & ((a % 12.0) > 8.0) & ((a % 12.0) < 11.0) & ((b % 1.0) < 0.5)
    paint = np.maximum(centre, stripes.astype(np.float32)) * (0.7 + 0.3 * patches)
    albedo = _mix(asphalt, np.full_like(asphalt, 0.9), paint)
    side = np.abs(b) > half_width
    if side.any():
        tile = 0.3 + 0.2 * hash2(seed[side], seed[side], seed[side] + 1)  # one size per surface
        _, _, u, v, h = _grid(a[side], b[side], 0.5, tile, seed[side] + 2, offset_rows=True)
        joint = np.minimum(np.minimum(u, 1 - u) * 0.5, np.minimum(v, 1 - v) * tile)
        stone = _mix(colors[side, 1], colors[side, 2], h) * (0.8 + 0.35 * grain[side])[:, None]
        albedo[side] = stone * (1.0 - 0.6 * _edge(joint, 0.01, footprint[side]))[:, None]
    curb = _edge(np.abs(np.abs(b) - half_width), 0.1, footprint)
    albedo = _mix(albedo, np.full_like(albedo, 0.65), curb)
    return albedo, np.zeros_like(albedo)


def wall(a, b, seed, colors, params, footprint):
    """Interior wall: wallpaper (stripes/diamonds), random posters and frames, stains."""
    period = 0.15 + 0.3 * params[:, 0]
    diamond = params[:, 1] > 0.5
    pattern_stripe = 0.5 + 0.5 * np.cos(2 * np.pi * a / period)
    pattern_diamond = (np.abs((a / period) % 1 - 0.5) + np.abs((b / period) % 1 - 0.5)) < 0.5
    pattern = np.where(diamond, pattern_diamond.astype(np.float32), pattern_stripe)
    pattern = 0.5 + (pattern - 0.5) * band_limit(1.0 / period, footprint)
    albedo = _mix(colors[:, 0], colors[:, 1], 0.7 * pattern)
    albedo *= (0.6 + 0.8 * fbm(a, b, seed + 3, footprint, 1.5, 7, gain=0.6))[:, None]
    return _posters(a, b, seed, albedo, footprint, cell=1.1, probability=0.7), np.zeros_like(albedo)


def _posters(a, b, seed, albedo, footprint, cell: float, probability: float):
    """Paint random rectangles and discs with their own colours, stripes and noise onto
    ``albedo``: one shape in a ``probability`` fraction of the cells of a ``cell``-metre grid."""
    col, row, u, v, h = _grid(a, b, cell, cell, seed + 61)
    k = np.flatnonzero(h < probability)  # cells with a shape; then the pixels inside it
    col, row, u, v, a, b, seed = col[k], row[k], u[k], v[k], a[k], b[k], seed[k]
    cx = 0.3 + 0.4 * hash2(col, row, seed + 67)
    cy = 0.3 + 0.4 * hash2(col, row, seed + 71)
    half_w = 0.1 + 0.2 * hash2(col, row, seed + 73)
    half_h = 0.1 + 0.2 * hash2(col, row, seed + 79)
    disc = hash2(col, row, seed + 83) < 0.35
    inside_rect = (np.abs(u - cx) < half_w) & (np.abs(v - cy) < half_h)
    inside_disc = (u - cx) ** 2 + (v - cy) ** 2 < half_w**2
    inside = np.flatnonzero(np.where(disc, inside_disc, inside_rect))
    col, row, a, b, seed = col[inside], row[inside], a[inside], b[inside], seed[inside]
    rgb = np.stack([hash2(col, row, seed + n) for n in (89, 97, 101)], 1)
    detail = fbm(a * 3.0, b * 3.0, seed + 103, footprint[k[inside]] * 3.0, 2.0, 4)
    stripes = hash2(np.floor(a / 0.05), np.floor(b / 0.3), seed + 107) < 0.3
    out = albedo.copy()
    out[k[inside]] = np.where(stripes[:, None], 1.0 - rgb, rgb) * (0.6 + 0.6 * detail)[:, None]
    return out


def floor(a, b, seed, colors, params, footprint):
    """Floor: wooden planks (params[0] < 0.5) or square tiles, both with per-element variation."""
    planks = params[:, 0] < 0.5
    size_a = np.where(planks, 1.2, 0.4)
    size_b = np.where(planks, 0.14, 0.4)
    _, _, u, v, h = _grid(a, b, size_a, size_b, seed + 3, offset_rows=True)
    grain = fbm(a * np.where(planks, 0.2, 1.0), b, seed + 5, footprint, 20.0, 4)
    base = _mix(colors[:, 0], colors[:, 1], h) * (0.5 + 0.9 * grain)[:, None]
    joint = np.minimum(np.minimum(u, 1 - u) * size_a, np.minimum(v, 1 - v) * size_b)
    albedo = base * (1.0 - 0.7 * _edge(joint, 0.004, footprint))[:, None]
    return albedo, np.zeros_like(albedo)


def object_surface(a, b, seed, colors, params, footprint):
    """Boxes in the scene (kiosks, crates, vehicles): colour patches, shapes and noise."""
    base = _mix(colors[:, 0], colors[:, 1], fbm(a, b, seed, footprint, 1.0, 6, gain=0.65))
    base *= (0.75 + 0.5 * fbm(a, b, seed + 9, footprint, 10.0, 3))[:, None]
    albedo = _posters(a, b, seed, base, footprint, cell=0.7, probability=0.6)
    return albedo, np.zeros_like(albedo)


MATERIALS = {
    Material.FACADE: facade,
    Material.GROUND: ground,
    Material.WALL: wall,
    Material.FLOOR: floor,
    Material.OBJECT: object_surface,
}
