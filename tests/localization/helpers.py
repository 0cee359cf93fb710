"""Small synthetic COLMAP maps for the localization tests (built with pycolmap, no images)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap


def look_at_pose(center: np.ndarray, target: np.ndarray) -> pycolmap.Rigid3d:
    """World-to-camera pose of a camera at ``center`` looking at ``target`` (y down)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ center)


def make_reconstruction(
    root: Path,
    num_images: int = 4,
    num_points: int = 200,
    model: str = "PINHOLE",
    params: tuple[float, ...] = (200.0, 200.0, 160.0, 120.0),
    size: tuple[int, int] = (320, 240),
    seed: int = 0,
) -> tuple[Path, np.ndarray, list[pycolmap.Rigid3d]]:
    """A model of ``num_images`` cameras on a line looking at a point cloud around z = 6.

    Every point is observed by every image that sees it (tracks of length up to ``num_images``).

    Returns:
        (model directory, points (P, 3), poses).
    """
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-3, -2, 4], [3, 2, 8], (num_points, 3))
    cam = pycolmap.Camera(model=model, width=size[0], height=size[1], params=list(params))
    cam.camera_id = 1
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    poses, tracks = [], [pycolmap.Track() for _ in range(num_points)]
    for i in range(num_images):
        center = np.array([0.4 * (i - num_images / 2), 0.0, 0.0])
        cfw = look_at_pose(center, np.array([0.0, 0.0, 6.0]))
        uv = cam.img_from_cam(cfw * xyz)
        image = pycolmap.Image(name=f"db/{i:03d}.png", keypoints=uv, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, cfw)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])
        for j in np.flatnonzero(inside):
            tracks[j].add_element(i + 1, int(j))
        poses.append(cfw)
    for j in range(num_points):
        if tracks[j].length() > 0:
            rec.add_point3D(xyz[j], tracks[j])
    out = Path(root) / "sfm"
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    return out, xyz, poses
