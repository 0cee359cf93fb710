"""COLMAP reference maps through pycolmap, converted once to numpy arrays.

:func:`read_model` loads a binary or text COLMAP model (3.x without rigs/frames or 4.x) and returns
an :class:`SfMModel`: per registered image (a "keyframe") its name, camera, world-to-camera pose
and the indices of the 3D points it observes; per 3D point its world position and track length.
Cameras are :class:`~dran_lightning.geometry.Camera` data in our pixel convention (COLMAP's +0.5
removed by ``Camera.from_colmap``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .colmap_format import check_model_files

_MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")


@dataclass(frozen=True)
class SfMModel:
    """A reference map as arrays (M keyframes, P points).

    Attributes:
        path: the model directory.
        image_names: ``M`` names relative to the image root, ordered by COLMAP image id.
        image_ids: ``(M,)`` int64 COLMAP image ids.
        camera_models: ``M`` COLMAP model names (``PINHOLE``...).
        cameras: ``(M, 10)`` float64 :class:`Camera` data (our pixel convention).
        R_cam_from_world: ``(M, 3, 3)`` float64 rotations; ``t_cam_from_world``: ``(M, 3)``.
        points3D: ``(P, 3)`` float64 world coordinates; ``point3D_ids``: ``(P,)`` int64 COLMAP ids.
        track_lengths: ``(P,)`` int64 number of observations in the whole model.
        observations: ``M`` arrays of unique point indices (into ``points3D``) seen by each image.
        keypoint_observations: the same points per image in the order of the image's 2D points,
            each at its first 2D point (the order in which the reference collects them,
            docs/reference.md §4.1).
    """

    path: Path
    image_names: tuple[str, ...]
    image_ids: np.ndarray
    camera_models: tuple[str, ...]
    cameras: np.ndarray
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    points3D: np.ndarray
    point3D_ids: np.ndarray
    track_lengths: np.ndarray
    observations: tuple[np.ndarray, ...]
    keypoint_observations: tuple[np.ndarray, ...]

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def index(self, name: str) -> int:
        """Keyframe index of an image name (``KeyError`` naming it when absent)."""
        try:
            return self.image_names.index(name)
        except ValueError:
            raise KeyError(f"image {name!r} is not in the model {self.path}") from None

    def observed_points(
        self, index: int, min_track_length: int = 1, order: Literal["index", "keypoints"] = "index"
    ) -> np.ndarray:
        """Point indices ``(K,)`` observed by keyframe ``index`` with a long enough track, in
        increasing order ("index") or in the order of the image's 2D points ("keypoints")."""
        if order not in ("index", "keypoints"):
            raise ValueError(f"order must be 'index' or 'keypoints', got {order!r}")
        obs = self.observations[index] if order == "index" else self.keypoint_observations[index]
        return obs[self.track_lengths[obs] >= min_track_length]


def model_files(path: str | Path) -> list[Path]:
    """The COLMAP files of a model directory (``.bin`` and ``.txt``), sorted by name."""
    path = Path(path)
    return sorted(
        p for p in path.iterdir() if p.stem in _MODEL_FILES and p.suffix in (".bin", ".txt")
    )


def _open_reconstruction(path: Path):
    """The ``pycolmap.Reconstruction`` in ``path``, its files checked first; with registered
    images and 3D points."""
    import pycolmap

    if not path.is_dir():
        raise FileNotFoundError(f"COLMAP model directory not found: {path}")
    stems = {p.stem for p in model_files(path)}
    missing = [s for s in ("cameras", "images", "points3D") if s not in stems]
    if missing:
        raise FileNotFoundError(
            f"no COLMAP model in {path}: missing {', '.join(m + '.bin/.txt' for m in missing)}"
        )
    try:
        check_model_files(path)
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises what its C++ reader threw
        raise ValueError(f"cannot read the COLMAP model in {path}: {err}") from err
    if not rec.reg_image_ids():
        raise ValueError(f"the COLMAP model in {path} has no registered images")
    if rec.num_points3D() == 0:
        raise ValueError(f"the COLMAP model in {path} has no 3D points (point-less model)")
    return rec


def _images(rec, image_ids: list[int], path: Path) -> tuple[list, list, list, list, list]:
    """Per registered image: name, camera model, our camera data (10,), R, t (cam_from_world)."""
    from dran_lightning.geometry import Camera

    names, models, cams, Rs, ts = [], [], [], [], []
    camera_cache: dict[int, tuple[str, np.ndarray]] = {}
    for image_id in image_ids:
        image = rec.image(image_id)
        if image.camera_id not in camera_cache:
            cam = rec.camera(image.camera_id)
            try:
                data = Camera.from_colmap(cam).data.double().numpy()
            except ValueError as err:
                raise ValueError(
                    f"camera {image.camera_id} of image {image.name!r} in {path}: {err}"
                ) from err
            camera_cache[image.camera_id] = (cam.model.name, data)
        model, data = camera_cache[image.camera_id]
        cam_from_world = image.cam_from_world().matrix()
        names.append(image.name)
        models.append(model)
        cams.append(data)
        Rs.append(cam_from_world[:, :3])
        ts.append(cam_from_world[:, 3])
    return names, models, cams, Rs, ts


def _points(rec, image_ids: list[int]) -> tuple[list, list, list, list[list[int]], list[list[int]]]:
    """Point ids, xyz, track lengths, and per registered image the indices of its points and
    the indices of the 2D points that observe them (in the same order)."""
    id_to_index = {image_id: i for i, image_id in enumerate(image_ids)}
    point_ids, xyz, track_lengths = [], [], []
    obs_lists: list[list[int]] = [[] for _ in image_ids]
    keypoint_lists: list[list[int]] = [[] for _ in image_ids]
    for p_index, (point_id, point) in enumerate(rec.points3D.items()):
        point_ids.append(point_id)
        xyz.append(point.xyz)
        elements = point.track.elements
        track_lengths.append(len(elements))
        for element in elements:
            k = id_to_index.get(element.image_id)
            if k is not None:
                obs_lists[k].append(p_index)
                keypoint_lists[k].append(element.point2D_idx)
    return point_ids, xyz, track_lengths, obs_lists, keypoint_lists


def _in_keypoint_order(points: list[int], keypoints: list[int]) -> np.ndarray:
    """``points`` ordered by the 2D point that observes them, each at its first one."""
    points = np.asarray(points, dtype=np.int64)
    ordered = points[np.argsort(np.asarray(keypoints, dtype=np.int64), kind="stable")]
    _, first = np.unique(ordered, return_index=True)
    return ordered[np.sort(first)]


def read_model(path: str | Path, image_root: str | Path | None = None) -> SfMModel:
    """Read a COLMAP model and check it is usable for localization.

    Args:
        path: the model directory (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``).
        image_root: when given, every image named in the model must exist under it.

    Raises:
        FileNotFoundError: no model in ``path``, or model images absent from ``image_root``.
        ValueError: an unreadable model (the structure of its files is checked first, see
            ``io.colmap_format``: a truncated file names itself), no registered images, no 3D
            points, or a camera model the geometry does not support.
    """
    path = Path(path)
    rec = _open_reconstruction(path)
    image_ids = sorted(rec.reg_image_ids())
    names, models, cams, Rs, ts = _images(rec, image_ids, path)
    point_ids, xyz, track_lengths, obs_lists, keypoint_lists = _points(rec, image_ids)
    if image_root is not None:
        image_root = Path(image_root)
        absent = [n for n in names if not (image_root / n).is_file()]
        if absent:
            shown = ", ".join(absent[:5]) + (" ..." if len(absent) > 5 else "")
            raise FileNotFoundError(
                f"{len(absent)} of {len(names)} images of the model {path} are absent from "
                f"{image_root}: {shown}"
            )
    return SfMModel(
        path=path,
        image_names=tuple(names),
        image_ids=np.asarray(image_ids, dtype=np.int64),
        camera_models=tuple(models),
        cameras=np.stack(cams),
        R_cam_from_world=np.stack(Rs),
        t_cam_from_world=np.stack(ts),
        points3D=np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        point3D_ids=np.asarray(point_ids, dtype=np.int64),
        track_lengths=np.asarray(track_lengths, dtype=np.int64),
        observations=tuple(np.unique(np.asarray(o, dtype=np.int64)) for o in obs_lists),
        keypoint_observations=tuple(map(_in_keypoint_order, obs_lists, keypoint_lists)),
    )
