"""On-disk cache of a map database (HDF5): per keyframe, what localization needs.

Layout of ``DB.h5``::

    attrs: format (int), fingerprint (JSON), complete (bool)
    names (M,) str; cameras (M, 10) f64; R_cam_from_world (M, 3, 3) f64; t_cam_from_world (M, 3)
    global_descriptors (M, D)                      (written when complete)
    keyframes/<index>/                             (one group per keyframe, index = row above)
        point_index (N,) i64 into the model's points; p3d (N, 3) f64 world coordinates
        hypercolumn (N, Ch); features_<l> (N, C_l) L2-normalised; confidences_<l> (N,)
        global_descriptor (D,)

Writing is resumable and atomic: a build writes ``DB.h5.partial`` keyframe by keyframe (each
group flushed as it is computed), a restarted build with the same fingerprint skips the groups
already there, and the finished file is renamed to ``DB.h5``, so ``DB.h5`` is never incomplete.
The fingerprint (a JSON dict: model files, image files, weights hash, options) decides whether a
cache or a partial build is still valid.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

FORMAT_VERSION = 1
NUM_LEVELS = 3


def file_signatures(root: str | Path, names: list[str] | tuple[str, ...]) -> str:
    """sha256 over ``(name, size, mtime_ns)`` of files under ``root`` (cheap change detection)."""
    digest = hashlib.sha256()
    root = Path(root)
    for name in names:
        stat = (root / name).stat()
        digest.update(f"{name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def state_dict_hash(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over the names, shapes, dtypes and bytes of a state dict (order independent)."""
    digest = hashlib.sha256()
    for key in sorted(state_dict):
        value = state_dict[key]
        if not isinstance(value, torch.Tensor):
            continue
        tensor = value.detach().cpu().contiguous()
        digest.update(f"{key}:{tuple(tensor.shape)}:{tensor.dtype}\n".encode())
        digest.update(tensor.view(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class KeyframeRecord:
    """The cached data of one keyframe (N points, float32 or float16 features).

    Attributes:
        point_index: ``(N,)`` int64 indices of the points in the model.
        p3d: ``(N, 3)`` float64 world coordinates.
        hypercolumn: ``(N, Ch)`` hypercolumn samples at the points' stride-4 reprojections.
        features: per level fine to coarse, ``(N, C_l)`` L2-normalised samples.
        confidences: per level, ``(N,)`` confidence samples.
        global_descriptor: ``(D,)``.
    """

    point_index: np.ndarray
    p3d: np.ndarray
    hypercolumn: np.ndarray
    features: tuple[np.ndarray, ...]
    confidences: tuple[np.ndarray, ...]
    global_descriptor: np.ndarray


def read_fingerprint(path: str | Path) -> dict | None:
    """The fingerprint of a database file, or None when it is absent or unreadable."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["fingerprint"])
    except (OSError, KeyError, ValueError):
        return None


class DatabaseWriter:
    """Resumable writer of ``path`` through ``path.partial`` (see the module docstring).

    Args:
        path: final database file.
        fingerprint: JSON-serialisable dict describing the inputs.
        names, cameras (M, 10), R_cam_from_world (M, 3, 3), t_cam_from_world (M, 3): keyframes.
        half: store hypercolumns and features as float16.
    """

    def __init__(
        self,
        path: str | Path,
        fingerprint: dict,
        names: tuple[str, ...],
        cameras: np.ndarray,
        R_cam_from_world: np.ndarray,
        t_cam_from_world: np.ndarray,
        half: bool = False,
    ):
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.dtype = np.float16 if half else np.float32
        text = json.dumps(fingerprint, sort_keys=True)
        if self.partial.exists() and read_fingerprint(self.partial) != json.loads(text):
            self.partial.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = h5py.File(self.partial, "a")
        if "names" not in self.file:
            self.file.attrs["format"] = FORMAT_VERSION
            self.file.attrs["fingerprint"] = text
            self.file.attrs["complete"] = False
            self.file.create_dataset(
                "names", data=np.array(names, dtype=object), dtype=h5py.string_dtype()
            )
            self.file.create_dataset("cameras", data=np.asarray(cameras, np.float64))
            self.file.create_dataset(
                "R_cam_from_world", data=np.asarray(R_cam_from_world, np.float64)
            )
            self.file.create_dataset(
                "t_cam_from_world", data=np.asarray(t_cam_from_world, np.float64)
            )
            self.file.create_group("keyframes")
            self.file.flush()
        self.num_keyframes = len(names)

    def done(self) -> set[int]:
        """Indices of the keyframes already written (complete groups only)."""
        return {int(k) for k, g in self.file["keyframes"].items() if g.attrs.get("complete")}

    def write(self, index: int, record: KeyframeRecord) -> None:
        """Write one keyframe and flush it to disk."""
        group_name = str(index)
        keyframes = self.file["keyframes"]
        if group_name in keyframes:
            del keyframes[group_name]
        g = keyframes.create_group(group_name)
        g.create_dataset("point_index", data=record.point_index.astype(np.int64))
        g.create_dataset("p3d", data=record.p3d.astype(np.float64))
        g.create_dataset("hypercolumn", data=record.hypercolumn.astype(self.dtype))
        g.create_dataset("global_descriptor", data=record.global_descriptor.astype(np.float32))
        for level in range(NUM_LEVELS):
            g.create_dataset(f"features_{level}", data=record.features[level].astype(self.dtype))
            g.create_dataset(
                f"confidences_{level}", data=record.confidences[level].astype(self.dtype)
            )
        g.attrs["complete"] = True
        self.file.flush()

    def finalize(self) -> Path:
        """Check every keyframe is there, write the descriptor matrix, rename into place."""
        missing = set(range(self.num_keyframes)) - self.done()
        if missing:
            raise RuntimeError(
                f"cannot finalize {self.path}: keyframes {sorted(missing)[:5]} missing"
            )
        keyframes = self.file["keyframes"]
        descriptors = np.stack(
            [keyframes[str(i)]["global_descriptor"][()] for i in range(self.num_keyframes)]
        )
        if "global_descriptors" in self.file:
            del self.file["global_descriptors"]
        self.file.create_dataset("global_descriptors", data=descriptors)
        self.file.attrs["complete"] = True
        self.file.close()
        os.replace(self.partial, self.path)
        return self.path

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    def __enter__(self) -> DatabaseWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DatabaseFile:
    """Read access to a finished database file (keyframe records read on demand).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a database file of this format, or an incomplete one.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"map database not found: {self.path}")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as err:
            raise ValueError(f"{self.path} is not a readable HDF5 map database: {err}") from err
        attrs = self.file.attrs
        if attrs.get("format") != FORMAT_VERSION or not attrs.get("complete"):
            self.file.close()
            raise ValueError(
                f"{self.path} is not a complete map database of format {FORMAT_VERSION} "
                f"(format {attrs.get('format')}, complete {attrs.get('complete')})"
            )
        self.fingerprint = json.loads(attrs["fingerprint"])
        self.names = tuple(
            n.decode() if isinstance(n, bytes) else n for n in self.file["names"][()]
        )
        self.cameras = self.file["cameras"][()]
        self.R_cam_from_world = self.file["R_cam_from_world"][()]
        self.t_cam_from_world = self.file["t_cam_from_world"][()]
        self.global_descriptors = self.file["global_descriptors"][()]

    def keyframe(self, index: int) -> KeyframeRecord:
        g = self.file["keyframes"][str(index)]
        return KeyframeRecord(
            point_index=g["point_index"][()],
            p3d=g["p3d"][()],
            hypercolumn=g["hypercolumn"][()],
            features=tuple(g[f"features_{level}"][()] for level in range(NUM_LEVELS)),
            confidences=tuple(g[f"confidences_{level}"][()] for level in range(NUM_LEVELS)),
            global_descriptor=g["global_descriptor"][()],
        )

    def keyframe_points(self, index: int) -> np.ndarray:
        """``(N, 3)`` float64 world points of keyframe ``index`` (its other arrays unread)."""
        return self.file["keyframes"][str(index)]["p3d"][()]

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()
