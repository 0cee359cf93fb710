"""Tiny datasets written by the tests in the real datasets' on-disk layouts, from views of the
procedural world (exact poses and an SfM-like COLMAP model)."""

from __future__ import annotations

from pathlib import Path

from datamodules.synthetic import build_reconstruction, camera_pose, make_scene, pinhole_K, render
from datamodules.synthetic.sfm import MapOptions
from dran_lightning.io.images import write_image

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
