"""Tiny datasets written by the tests in the real datasets' on-disk layouts, from views of the
procedural world (exact poses and an SfM-like COLMAP model)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from dran_lightning.io.images import write_image
from dran_lightning.world import (
    build_reconstruction,
    camera_pose,
    make_scene,
    pinhole_K,
    render,
)
from dran_lightning.world.render import render_distorted
from dran_lightning.world.sfm import MapOptions

SCENE_SEED = 5


def street_views(size, poses, condition="overcast"):
    scene = make_scene("street", SCENE_SEED)
    K = pinhole_K(*size, 70.0)
    return [render(scene, T, K, size, condition, seed=i) for i, T in enumerate(poses)]


def write_megadepth_scene(root: Path, scene: str, size=(96, 72), num_views=5, rolled=(2,)) -> None:
    """``<root>/Undistorted_SfM/<scene>/{images,sparse}``; the views in ``rolled`` are taken with
    the camera rolled by -90 degrees (sideways photos that preprocessing must turn upright)."""
    poses = [
        camera_pose(
            [4.0 + 0.6 * i, 0.3 * (i % 2), 1.6], 25.0 + 3 * i, 0.0, -90.0 if i in rolled else 0.0
        )
        for i in range(num_views)
    ]
    views = street_views(size, poses)
    names = [f"{scene}_{i:02d}.jpg" for i in range(num_views)]
    base = root / "Undistorted_SfM" / scene
    for name, view in zip(names, views):
        write_image(base / "images" / name, view.image)
    rec = build_reconstruction(views, names, MapOptions(max_corners=400, min_track_length=2))
    (base / "sparse").mkdir(parents=True, exist_ok=True)
    rec.write(str(base / "sparse"))


def _cmu_render(scene, T, sensor, seed):
    """A 1024x768 image of the sensor's OPENCV camera: rendered at 1/8 size, upsampled."""
    from dran_lightning.datamodules.cmu import CAMERAS

    fx, fy, cx, cy, *dist = CAMERAS[sensor]
    s = 0.125
    K = np.array([[fx * s, 0, cx * s - 0.5], [0, fy * s, cy * s - 0.5], [0, 0, 1]])
    view = render_distorted(scene, T, K, dist, (128, 96), "overcast", seed)
    return cv2.resize(view.image, (1024, 768), interpolation=cv2.INTER_LINEAR), K


def write_cmu_slice(root: Path, n: int, num_db: int = 5, num_queries: int = 3) -> None:
    """``<root>/slice<n>/{database,query,camera-poses}`` and its COLMAP model."""
    scene = make_scene("street", SCENE_SEED + n)
    base = root / f"slice{n}"
    db_poses = [camera_pose([3.0 + 0.8 * i, 0.0, 1.6], 20.0 + 2 * i) for i in range(num_db)]
    q_poses = [
        camera_pose([3.3 + 1.1 * i, 0.4, 1.7], 24.0 - 3 * i, 2.0) for i in range(num_queries)
    ]
    db_names = [f"img_{i:05d}_c{i % 2}_{1000 + i}us.jpg" for i in range(num_db)]
    q_names = [f"img_{100 + i:05d}_c{(i + 1) % 2}_{2000 + i}us.jpg" for i in range(num_queries)]
    pinhole_views = []
    for i, (name, T) in enumerate(zip(db_names, db_poses)):
        image, K = _cmu_render(scene, T, name.split("_")[2], i)
        write_image(base / "database" / name, image)
        pinhole_views.append(render(scene, T, K, (128, 96), "overcast", seed=i))
    lines = []
    for i, (name, T) in enumerate(zip(q_names, q_poses)):
        write_image(base / "query" / name, _cmu_render(scene, T, name.split("_")[2], 50 + i)[0])
        x, y, z, w = pycolmap.Rotation3d(T[:3, :3]).quat
        centre = -T[:3, :3].T @ T[:3, 3]
        lines.append(" ".join(map(str, [name, w, x, y, z, *centre])))
    (base / "camera-poses").mkdir(parents=True, exist_ok=True)
    (base / "camera-poses" / f"slice{n}.txt").write_text("\n".join(lines) + "\n")
    rec = build_reconstruction(
        pinhole_views, db_names, MapOptions(max_corners=400, min_track_length=2)
    )
    model = base / "sfm_superpoint+superglue" / "model"
    model.mkdir(parents=True)
    rec.write(str(model))
