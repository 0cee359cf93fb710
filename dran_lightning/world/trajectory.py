"""Camera poses along a scene's path: reference (database) views and perturbed query views."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .render import camera_pose
from .scene import Scene


@dataclass(frozen=True)
class QueryPerturbation:
    """Ranges of the offsets of a query from the path (metres, degrees), drawn uniformly.

    Lateral offsets (perpendicular to the path, in the ground plane) and yaw offsets have a random
    sign and a magnitude in the given (min, max) range; pitch and roll are symmetric, and so is
    the height offset when ``height`` is one number h (U(-h, h)); a pair (lo, hi) draws it from
    U(lo, hi) (e.g. (-0.6, 1.0) puts a path at 1.6 m between 1.0 and 2.6 m).
    """

    lateral: tuple[float, float] = (0.5, 1.5)
    height: float | tuple[float, float] = 0.3
    yaw: tuple[float, float] = (3.0, 12.0)
    pitch: float = 6.0
    roll: float = 3.0


def path_length(scene: Scene) -> float:
    """Length of the scene's camera path polyline in metres."""
    return float(np.linalg.norm(np.diff(scene.path, axis=0), axis=1).sum())


def path_frame(scene: Scene, s: float) -> tuple[np.ndarray, float]:
    """Point (3,) at arc length ``s`` (clamped; wrapped on closed paths) and the tangent heading."""
    seg = np.diff(scene.path, axis=0).astype(np.float64)
    lengths = np.linalg.norm(seg, axis=1)
    total = lengths.sum()
    closed = np.allclose(scene.path[0], scene.path[-1])
    s = s % total if closed else float(np.clip(s, 0.0, total))
    k = int(np.clip(np.searchsorted(np.cumsum(lengths), s, side="right"), 0, len(seg) - 1))
    start = s - (np.cumsum(lengths)[k] - lengths[k])
    point = scene.path[k] + seg[k] * (start / lengths[k])
    return point.astype(np.float64), float(np.degrees(np.arctan2(seg[k, 1], seg[k, 0])))


def db_arc_positions(scene: Scene, num: int, spacing: float) -> np.ndarray:
    """Arc lengths (num,) of ``num`` db views ``spacing`` m apart (squeezed to fit the path)."""
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    spacing = min(spacing, path_length(scene) / num)
    return np.arange(num) * spacing


def db_pose(scene: Scene, index: int, s: float) -> np.ndarray:
    """World-to-camera (4, 4) of db view ``index`` at arc length ``s``: level camera whose yaw
    cycles through the scene's ``yaw_offsets_deg``."""
    point, heading = path_frame(scene, s)
    offset = scene.yaw_offsets_deg[index % len(scene.yaw_offsets_deg)]
    return camera_pose(point, heading + offset)


def query_pose(
    scene: Scene,
    s: float,
    rng: np.random.Generator,
    perturbation: QueryPerturbation = QueryPerturbation(),
    yaw_offset: float | None = None,
) -> np.ndarray:
    """World-to-camera (4, 4) of a query near arc length ``s``, off the path by ``perturbation``;
    its base heading is the tangent plus ``yaw_offset`` (default: one of the db yaw offsets, drawn
    at random)."""
    point, heading = path_frame(scene, s)
    p = perturbation
    if yaw_offset is None:
        yaw_offset = float(rng.choice(scene.yaw_offsets_deg))
    side = np.radians(heading + 90.0)
    lateral = rng.choice([-1.0, 1.0]) * rng.uniform(*p.lateral)
    point = point + lateral * np.array([np.cos(side), np.sin(side), 0.0])
    low, high = (-p.height, p.height) if np.isscalar(p.height) else p.height
    point[2] += rng.uniform(low, high)
    yaw = heading + yaw_offset + rng.choice([-1.0, 1.0]) * rng.uniform(*p.yaw)
    return camera_pose(point, yaw, rng.uniform(-p.pitch, p.pitch), rng.uniform(-p.roll, p.roll))
