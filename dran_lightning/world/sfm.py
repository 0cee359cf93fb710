"""An SfM-like COLMAP map of rendered reference views, built from exact geometry.

Corners are detected in every view (``cv2.goodFeaturesToTrack`` + sub-pixel refinement) and lifted
to 3D with the rendered depth (inverse depth interpolated bilinearly, exact on planes; only where
the four neighbouring pixels see the same surface). Each lifted corner of view i is reprojected
into the views j within ``max_view_gap``; where it is visible there (same surface, consistent
depth) it is merged with the detected corner of j nearest to the reprojection (within
``match_radius`` pixels, lifts agreeing in 3D), or else observed at the reprojection itself.
Tracks are the connected components of the merges; the 3D point is the mean of their lifts,
observations farther than ``max_reprojection_error`` from it are dropped, and a point is kept when
at least ``min_track_length`` views observe it (one observation per view). Observations are the
detected corners or reprojections, plus optional Gaussian noise."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from dran_lightning.geometry import Camera

from .pinhole import lift, project
from .render import RenderedView


@dataclass(frozen=True)
class MapOptions:
    """Corner detection and track building knobs (pixels are at the render resolution)."""

    max_corners: int = 1500
    quality_level: float = 0.01
    min_distance: int = 4
    match_radius: float = 1.5
    depth_tolerance: float = 0.01  # relative
    min_track_length: int = 3
    max_view_gap: int = 12  # only views whose indices differ by at most this are matched
    max_reprojection_error: float = 2.0  # observations farther from the mean point are dropped
    keypoint_noise_px: float = 0.0


@dataclass(frozen=True)
class _Keypoints:
    xy: np.ndarray  # (N, 2) pixel-centre convention
    xyz: np.ndarray  # (N, 3) world, NaN where the lift is invalid
    surface: np.ndarray  # (N,) quad index, -1 where invalid
    index_map: np.ndarray  # (H, W) int32 keypoint index at the rounded location, -1 elsewhere


def _detect_and_lift(view: RenderedView, options: MapOptions) -> _Keypoints:
    gray = cv2.cvtColor((view.image * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    height, width = gray.shape
    corners = cv2.goodFeaturesToTrack(
        gray, options.max_corners, options.quality_level, options.min_distance, blockSize=5
    )
    if corners is None:
        corners = np.zeros((0, 1, 2), np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
    if len(corners):
        corners = cv2.cornerSubPix(gray, corners, (3, 3), (-1, -1), criteria)
    xy = corners.reshape(-1, 2).astype(np.float64)
    inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] <= width - 2) & (xy[:, 1] <= height - 2)
    xy = xy[inside]
    x0, y0 = np.floor(xy).astype(int).T
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    quads = np.stack([view.surface[y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)], 1)
    inv = np.stack(
        [1.0 / np.maximum(view.depth[y0 + dy, x0 + dx], 1e-6) for dy in (0, 1) for dx in (0, 1)], 1
    )
    valid = (quads == quads[:, :1]).all(1) & (quads[:, 0] >= 0)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    z = 1.0 / (inv * w).sum(1)
    K, T = view.K, view.cam_from_world
    p_cam = lift(K, xy, z)
    xyz = (p_cam - T[:3, 3]) @ T[:3, :3]
    xyz[~valid] = np.nan
    index_map = np.full((height, width), -1, np.int32)
    rounded = np.round(xy).astype(int)
    index_map[rounded[:, 1], rounded[:, 0]] = np.arange(len(xy))
    return _Keypoints(xy, xyz, np.where(valid, quads[:, 0], -1), index_map)


def _project_into(kp_i: _Keypoints, kp_j: _Keypoints, view_j: RenderedView, options: MapOptions):
    """Reproject the lifted corners of view i into view j.

    Returns ``(matches (M, 2), extra_src (E,), extra_uv (E, 2))``: pairs (i, j) of corners whose
    geometry agrees, and the corners of i visible in j (same surface, consistent depth) with no
    detected corner there, with their reprojections (which become new observations in j).
    """
    src = np.flatnonzero(kp_i.surface >= 0)
    K, T = view_j.K, view_j.cam_from_world
    p = kp_i.xyz[src] @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = project(K, p)
    height, width = view_j.depth.shape
    ok = (
        (z > 0.05)
        & (uv[:, 0] >= 1)
        & (uv[:, 1] >= 1)
        & (uv[:, 0] < width - 2)
        & (uv[:, 1] < height - 2)
    )
    src, uv, z = src[ok], uv[ok], z[ok]
    r = np.round(uv).astype(int)
    seen = view_j.surface[r[:, 1], r[:, 0]] == kp_i.surface[src]
    seen &= np.abs(view_j.depth[r[:, 1], r[:, 0]] - z) < options.depth_tolerance * z + 0.02
    src, uv, r, z = src[seen], uv[seen], r[seen], z[seen]
    best = np.full(len(src), -1)
    best_d = np.full(len(src), options.match_radius)
    for dy in (-2, -1, 0, 1, 2):
        for dx in (-2, -1, 0, 1, 2):
            cand = kp_j.index_map[
                np.clip(r[:, 1] + dy, 0, height - 1), np.clip(r[:, 0] + dx, 0, width - 1)
            ]
            has = cand >= 0
            d = np.full(len(src), np.inf)
            d[has] = np.linalg.norm(kp_j.xy[cand[has]] - uv[has], axis=1)
            better = d < best_d
            best[better], best_d[better] = cand[better], d[better]
    matched = best >= 0
    dst = best[matched]
    agree = np.linalg.norm(kp_j.xyz[dst] - kp_i.xyz[src[matched]], axis=1) < (
        options.depth_tolerance * z[matched] + 0.02
    )
    agree &= kp_j.surface[dst] == kp_i.surface[src[matched]]
    matches = np.stack([src[matched][agree], dst[agree]], 1)
    return matches, src[~matched], uv[~matched]


def _union(parent: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """Merge the sets of the node pairs (a[k], b[k]) in the union-find forest ``parent`` (in place).

    Every node points to a smaller or equal index, so roots are the smallest member of each set."""
    while True:
        _compress(parent)
        ra, rb = parent[a], parent[b]
        differ = ra != rb
        if not differ.any():
            return
        parent[np.maximum(ra[differ], rb[differ])] = np.minimum(ra[differ], rb[differ])


def _compress(parent: np.ndarray) -> None:
    """Point every node of ``parent`` directly to its root (in place)."""
    while True:
        grand = parent[parent]
        if np.array_equal(grand, parent):
            return
        parent[:] = grand


def build_reconstruction(
    views: list[RenderedView], names: list[str], options: MapOptions = MapOptions(), seed: int = 0
) -> pycolmap.Reconstruction:
    """COLMAP reconstruction of the reference ``views`` (one shared PINHOLE camera, image ids 1..n,
    images named ``names``, points with tracks); see the module docstring."""
    if len(views) != len(names) or not views:
        raise ValueError(
            f"expected one name per view and at least one view, got {len(views)} views"
            f" and {len(names)} names"
        )
    keypoints = [_detect_and_lift(v, options) for v in views]
    starts = np.cumsum([0] + [len(k.xy) for k in keypoints])
    parent = np.arange(starts[-1])
    extra_src, extra_view, extra_uv = [], [], []  # reprojections without a detected corner
    for i in range(len(views)):
        for j in range(
            max(0, i - options.max_view_gap), min(len(views), i + 1 + options.max_view_gap)
        ):
            if i == j:
                continue
            matches, src, uv = _project_into(keypoints[i], keypoints[j], views[j], options)
            _union(parent, matches[:, 0] + starts[i], matches[:, 1] + starts[j])
            extra_src.append(src + starts[i])
            extra_view.append(np.full(len(src), j))
            extra_uv.append(uv)
    _compress(parent)
    view_of = np.repeat(np.arange(len(views)), np.diff(starts))
    xyz = np.concatenate([k.xyz for k in keypoints])
    valid = np.concatenate([k.surface for k in keypoints]) >= 0
    sums = np.zeros((len(parent), 3))
    np.add.at(sums, parent[valid], xyz[valid])
    counts = np.bincount(parent[valid], minlength=len(parent))
    points = sums / np.maximum(counts, 1)[:, None]  # (corners, 3), meaningful at valid roots
    # observations: detected corners first, then reprojections; one per (track, view)
    extra_src = np.concatenate(extra_src)
    track = np.concatenate([parent, parent[extra_src]])
    obs_view = np.concatenate([view_of, np.concatenate(extra_view)])
    obs_xy = np.concatenate(
        [
            np.concatenate([k.xy for k in keypoints]).reshape(-1, 2),
            np.concatenate(extra_uv).reshape(-1, 2),
        ]
    )
    _, first = np.unique(track * len(views) + obs_view, return_index=True)
    keep = first[valid[track[first]]]
    keep = keep[
        _reprojection_error(views, points[track[keep]], obs_view[keep], obs_xy[keep])
        < options.max_reprojection_error
    ]
    roots, length = np.unique(track[keep], return_counts=True)
    keep = keep[np.isin(track[keep], roots[length >= options.min_track_length])]
    return _to_colmap(
        views, names, points, view_of, track[keep], obs_view[keep], obs_xy[keep], options, seed
    )


def _reprojection_error(views, xyz, view_index, xy) -> np.ndarray:
    """Pixel distance (N,) between the projections of ``xyz (N, 3)`` into ``views[view_index]``
    and the observations ``xy (N, 2)``."""
    T = np.stack([v.cam_from_world for v in views])[view_index]
    K = np.stack([v.K for v in views])[view_index]
    p = np.einsum("nij,nj->ni", T[:, :3, :3], xyz) + T[:, :3, 3]
    uv = project(K, p)
    return np.linalg.norm(uv - xy, axis=1)


def _to_colmap(views, names, points, view_of, track, obs_view, obs_xy, options, seed):
    """Reconstruction from the observations (track root, view, xy); ``points[root]`` is the 3D
    point of a track, coloured from its root corner's view."""
    height, width = views[0].depth.shape
    K = views[0].K
    camera = Camera.from_K(K, width, height, model="PINHOLE").to_colmap(camera_id=1)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    rng = np.random.default_rng(seed)
    point2d_index = np.empty(len(track), np.int64)
    for i, view in enumerate(views):
        rows = np.flatnonzero(obs_view == i)
        point2d_index[rows] = np.arange(len(rows))
        xy = obs_xy[rows] + rng.normal(0.0, options.keypoint_noise_px, (len(rows), 2))
        keypoints = Camera.pixels_to_colmap(xy)
        image = pycolmap.Image(name=names[i], keypoints=keypoints, camera_id=1, image_id=i + 1)
        T = view.cam_from_world
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])
        )
    order = np.argsort(track, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(track[order])) + 1) if len(order) else []
    for group in groups:
        root = int(track[group[0]])
        elements = [
            pycolmap.TrackElement(int(obs_view[g]) + 1, int(point2d_index[g])) for g in group
        ]
        point_track = pycolmap.Track()
        point_track.add_elements(elements)
        rec.add_point3D(points[root], point_track, _color(views[view_of[root]], points[root]))
    return rec


def _color(view: RenderedView, xyz: np.ndarray) -> np.ndarray:
    """uint8 RGB (3,) of ``view`` at the projection of the world point ``xyz (3,)``."""
    p = view.cam_from_world[:3, :3] @ xyz + view.cam_from_world[:3, 3]
    uv = project(view.K, p)
    height, width = view.depth.shape
    x, y = np.clip(np.round(uv).astype(int), 0, [width - 1, height - 1])
    return (view.image[y, x] * 255).astype(np.uint8)
