"""Small synthetic COLMAP maps for the localization tests (built with pycolmap, no images)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import torch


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


def smooth_texture(size: tuple[int, int], seed: int) -> np.ndarray:
    """A smooth random RGB image ``(H, W, 3)`` float32 in [0, 1] (sum of upsampled noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    w, h = size
    image = np.zeros((h, w, 3), np.float32)
    for cells, weight in ((4, 1.0), (10, 0.6), (24, 0.35)):
        noise = rng.random((cells, cells * w // h + 1, 3)).astype(np.float32)
        image += weight * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    image -= image.min()
    return image / image.max()


def write_images(root: Path, names: list[str], size: tuple[int, int], seed: int = 0) -> None:
    """Write a distinct smooth texture per name under ``root`` (PNG)."""
    from dran_lightning.io.images import write_image

    for i, name in enumerate(names):
        (Path(root) / name).parent.mkdir(parents=True, exist_ok=True)
        write_image(Path(root) / name, smooth_texture(size, seed + i))


class TextureNet(torch.nn.Module):
    """A stand-in for ``DRANNet`` with exact, distinctive features of the image itself.

    Fixed zero-mean random filters on the image: their responses (L2-normalised per pixel) are the
    hypercolumn at stride 4 and, smoothed, the alignment features at strides 1, 4 and 16, so a
    query identical to a keyframe matches it exactly. Same ``forward`` signature as ``DRANNet``.
    """

    def __init__(self, channels: int = 24, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        filters = torch.randn(channels, 3, 7, 7, generator=g)
        self.register_buffer("filters", filters - filters.mean(dim=(2, 3), keepdim=True))
        self.config = {"channels": channels, "seed": seed}

    def forward(self, image, outputs=(), hypercolumn="full", scales=(1.0,), compute_dtype=None):
        import torch.nn.functional as F

        from dran_lightning.models import NetOutput

        response = F.conv2d(image - 0.5, self.filters, padding=3)
        smooth = F.avg_pool2d(response, 5, stride=1, padding=2, count_include_pad=False)
        levels = [F.avg_pool2d(smooth, s) if s > 1 else smooth for s in (1, 4, 16)]
        hc = F.normalize(F.avg_pool2d(response, 4), dim=1)
        if hypercolumn == "light":
            hc = hc[:, : hc.shape[1] // 2]
        pooled = [
            F.normalize(F.adaptive_avg_pool2d(x - x.mean(), (4, 4)).flatten(1), dim=-1)
            for x in (F.interpolate(image, scale_factor=s, mode="bilinear") for s in scales)
        ]
        return NetOutput(
            global_descriptor=F.normalize(torch.stack(pooled).mean(0), dim=-1),
            hypercolumn=hc,
            features=levels,
            confidences=[torch.full_like(f[:, :1], 0.5) for f in levels],
        )


class StubDRAN(torch.nn.Module):
    """``DRAN``'s interface (``extractor``, ``optimizer``, ``pad``) around :class:`TextureNet`."""

    def __init__(self, pad: int = 2, seed: int = 0):
        super().__init__()
        from dran_lightning.optim import FeatureMetricLM

        self.pad = pad
        self.extractor = TextureNet(seed=seed)
        self.optimizer = torch.nn.ModuleList(FeatureMetricLM(pad=pad) for _ in range(3))
