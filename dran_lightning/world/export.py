"""Export a procedural scene as a visual-localization dataset (a map, queries and their ground
truth) in the ecosystem's formats.

Layout (names in the files are relative to ``<root>/images``)::

    <root>/images/db/0000.png ...             reference views (day), along the scene's path
    <root>/images/query/<condition>/0000.png  queries, off the path, one folder per condition
    <root>/sfm/                               COLMAP binary model of the db views (see `sfm`)
    <root>/queries_with_intrinsics.txt        name MODEL W H params... (COLMAP convention)
    <root>/gt_poses.txt                       name qw qx qy qz tx ty tz (world-to-camera)
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap

from dran_lightning.geometry import Camera
from dran_lightning.io.images import write_image
from dran_lightning.io.lists import QueryEntry, write_poses, write_query_list

from .appearance import appearance
from .render import pinhole_K, render, render_distorted
from .scene import Scene, SceneKind, make_scene
from .sfm import MapOptions, build_reconstruction
from .trajectory import QueryPerturbation, db_arc_positions, db_pose, path_length, query_pose

logger = logging.getLogger(__name__)

QueryModel = Literal["PINHOLE", "SIMPLE_RADIAL", "OPENCV"]
QUERY_DISTORTION = {  # (k1, k2, p1, p2)
    "PINHOLE": (0.0, 0.0, 0.0, 0.0),
    "SIMPLE_RADIAL": (-0.08, 0.0, 0.0, 0.0),
    "OPENCV": (-0.12, 0.03, 4e-4, -3e-4),
}


@dataclass(frozen=True)
class ExportPaths:
    """Paths of an exported scene and its image names (relative to ``images``)."""

    root: Path
    images: Path
    sfm: Path
    queries: Path
    gt_poses: Path
    db_names: tuple[str, ...]
    query_names: tuple[str, ...]


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3)."""
    x, y, z, w = pycolmap.Rotation3d(np.asarray(R, np.float64)).quat
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def export_scene(
    root: str | Path,
    seed: int = 0,
    num_db: int = 40,
    queries_per_condition: int = 10,
    conditions: Sequence[str] = ("day", "night"),
    image_size: tuple[int, int] = (640, 480),
    scene: SceneKind = "street",
    fov_deg: float = 60.0,
    query_fov_deg: float | None = None,
    db_spacing: float = 1.5,
    perturbation: QueryPerturbation | None = None,
    map_options: MapOptions | None = None,
    query_model: QueryModel = "PINHOLE",
    supersample: int = 1,
) -> ExportPaths:
    """Render a scene's db and query views and write the layout of the module docstring.

    Args:
        root: output folder (created; existing files are overwritten).
        seed: seed of the scene, the query poses and the sensor noise.
        num_db: number of reference views, ``db_spacing`` metres apart along the path.
        queries_per_condition: queries per appearance condition.
        conditions: appearance conditions of the queries (see `appearance.CONDITIONS`).
        image_size: (width, height) of all views.
        scene: "street", "room" or "courtyard".
        fov_deg: horizontal field of view of the db views' PINHOLE camera.
        query_fov_deg: horizontal field of view of the queries' camera (None: ``fov_deg``).
        perturbation: offsets of the queries from the path (default `QueryPerturbation()`).
        map_options: corner/track options of the COLMAP map; the corner budget defaults to one
            corner per 200 pixels.
        query_model: camera model of the queries: "PINHOLE" (the db camera), "SIMPLE_RADIAL"
            (k = -0.08) or "OPENCV" (k1, k2, p1, p2 = -0.12, 0.03, 4e-4, -3e-4); distorted
            queries are rendered through that distortion (`render_distorted`).
        supersample: shading samples per pixel and axis of every view (anti-aliasing).

    Returns:
        The `ExportPaths` of what was written.
    """
    _check_arguments(num_db, queries_per_condition, conditions, query_model)
    width, height = image_size
    if map_options is None:
        map_options = MapOptions(max_corners=max(200, width * height // 200))
    perturbation = QueryPerturbation() if perturbation is None else perturbation
    root = Path(root)
    world = make_scene(scene, seed)
    K = pinhole_K(width, height, fov_deg)
    rng = np.random.default_rng(seed)
    arc = db_arc_positions(world, num_db, db_spacing)
    db_names = _export_map(world, arc, K, image_size, seed, supersample, map_options, root)
    span = min(arc[-1], path_length(world))
    K_query = K if query_fov_deg is None else pinhole_K(width, height, query_fov_deg)
    views = _QueryViews(world, K_query, image_size, query_model, perturbation, supersample)
    shots = [
        (c, f"query/{c}/{k:04d}.png") for c in conditions for k in range(queries_per_condition)
    ]
    _export_queries(views, shots, span, rng, root)
    files = [root / f for f in ("images", "sfm", "queries_with_intrinsics.txt", "gt_poses.txt")]
    return ExportPaths(root, *files, tuple(db_names), tuple(name for _, name in shots))


def _export_map(
    world: Scene,
    arc: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    seed: int,
    supersample: int,
    map_options: MapOptions,
    root: Path,
) -> list[str]:
    """Render the db views at arc lengths ``arc`` (num_db,) by day into ``root/images/db/`` and
    write their COLMAP model to ``root/sfm/``; the db image names."""
    db_names, db_views = [], []
    for i, s in enumerate(arc):
        name = f"db/{i:04d}.png"
        view = render(world, db_pose(world, i, s), K, image_size, "day", seed + i, supersample)
        write_image(root / "images" / name, view.image)
        db_names.append(name)
        db_views.append(view)
    rec = build_reconstruction(db_views, db_names, map_options, seed)
    sfm_dir = root / "sfm"
    sfm_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(sfm_dir))
    logger.info("exported %d db views and %d points to %s", len(arc), rec.num_points3D(), sfm_dir)
    return db_names


def _export_queries(
    views: _QueryViews,
    shots: Sequence[tuple[str, str]],
    span: float,
    rng: np.random.Generator,
    root: Path,
) -> None:
    """Render the queries ``shots`` (condition, image name) into ``root/images/`` and write their
    list and ground-truth poses."""
    entries, poses = [], {}
    for condition, name in shots:
        image, T = views.draw(condition, span, rng)
        write_image(root / "images" / name, image)
        entries.append(views.entry(name))
        poses[name] = (rotation_to_quaternion(T[:3, :3]), T[:3, 3])
    write_query_list(root / "queries_with_intrinsics.txt", entries)
    write_poses(root / "gt_poses.txt", poses)


def _check_arguments(
    num_db: int, queries_per_condition: int, conditions: Sequence[str], query_model: str
) -> None:
    """Raise ``ValueError`` on arguments of `export_scene` that it cannot export."""
    if query_model not in QUERY_DISTORTION:
        raise ValueError(
            f"query_model must be one of {sorted(QUERY_DISTORTION)}, got {query_model!r}"
        )
    if num_db < 2 or queries_per_condition < 0:
        raise ValueError(
            f"need num_db >= 2 and queries_per_condition >= 0, got {num_db} and "
            f"{queries_per_condition}"
        )
    for condition in conditions:
        appearance(condition)  # validates the name before any rendering


@dataclass(frozen=True)
class _QueryViews:
    """The queries' camera (intrinsics ``K`` with ``model``'s distortion) and their rendering."""

    world: Scene
    K: np.ndarray
    image_size: tuple[int, int]
    model: QueryModel
    perturbation: QueryPerturbation
    supersample: int

    def draw(self, condition: str, span: float, rng: np.random.Generator):
        """A query off the path within arc length ``span`` under a random variation of
        ``condition``: its image (H, W, 3) and world-to-camera pose (4, 4), drawn from ``rng``."""
        T = query_pose(self.world, rng.uniform(0.0, span), rng, self.perturbation)
        look = appearance(condition, rng)
        noise_seed = int(rng.integers(2**31))
        args = (self.image_size, look, noise_seed, self.supersample)
        if self.model == "PINHOLE":
            view = render(self.world, T, self.K, *args)
        else:
            view = render_distorted(self.world, T, self.K, QUERY_DISTORTION[self.model], *args)
        return view.image, T

    def entry(self, name: str) -> QueryEntry:
        """The query list's line of query ``name``."""
        width, height = self.image_size
        camera = Camera.from_K(self.K, width, height, QUERY_DISTORTION[self.model], self.model)
        *_, params = camera.colmap_params()
        return QueryEntry(name, self.model, width, height, tuple(params))
