"""On-disk cache of a map database (HDF5): per keyframe, what localization needs.

Layout of ``DB.h5`` (format 5)::

    attrs: format (int), storage ("exact" or "compact"), fingerprint (JSON), model_signatures
           (JSON), complete (bool), checksum (of the six arrays below)
    names (M,) str; cameras (M, 10) f64; R_cam_from_world (M, 3, 3) f64; t_cam_from_world (M, 3)
    image_signatures (M,) str: JSON signature of the image each keyframe record was computed from
    global_descriptors (M, D)
    keyframes/<index>/                             (one group per keyframe, index = row above)
        global_descriptor (D,) f32; lm_valid (N,) bool: the points the LM may use (valid at
        every level); attrs: complete (bool), checksum (of its datasets), image (JSON signature)
        exact storage:
            point_index (N,) i64 into the model's points; p3d (N, 3) f64 world coordinates
            hypercolumn (N, Ch); features_<l> (N, C_l) L2-normalised; confidences_<l> (N,)
            (float32, or float16 with ``half``)
        compact storage (:class:`CompactRecord`):
            point_index (N,) i32 into points3D below
            hypercolumn (N, d) i8, hypercolumn_scale (N,) f32: coordinates in ``basis``
            features_<l> (N, C_l) i8, feature_scales (N, 3) f32; confidences (N, 3) u8
    compact storage, written when a build starts (attrs layout_checksum: of these two):
        basis (Ch, d) f32: orthonormal leading principal directions of the map's hypercolumns
        points3D (P, 3) f64: the model's points in world coordinates

The compact storage quantises to int8 with a scale per row: ``x = code * scale`` with ``scale =
max|x| / 127``, so every value is within ``scale / 2`` of the stored one; confidences, in (0, 1),
as ``round(255 c)``, within ``1 / 510``. Hypercolumns are kept as their coordinates in ``basis``
(learned on the map's own samples when the build starts and kept by resumed builds and repairs):
``Ch`` float32 values become ``d`` bytes, and a query is matched in that subspace.

Writing is resumable and atomic: a build writes ``DB.h5.partial`` keyframe by keyframe (each
group flushed as it is computed), a restarted build with the same fingerprint keeps the records
already there, and the finished file (the arrays above written last) is renamed to ``DB.h5``, so
``DB.h5`` is never incomplete and is only ever replaced as a whole.

Integrity: every keyframe record carries a CRC-32 of its datasets (names, dtypes, shapes and
bytes), checked each time it is read; the file's arrays carry one, checked when it is opened, and
HDF5 writes its own metadata with checksums. A failed check raises
:class:`DamagedDatabaseError` naming the file and the record. CRC-32 finds accidental damage (a
disk, a copy, a program writing over the file), not a deliberate forgery.

Signatures: the fingerprint (JSON: the sha256 of each model file, the hash of the network
weights, the options, the format) says for which inputs a file or a partial build was made.
Each record also stores the signature of its image file, :func:`file_signature`: size, mtime,
ctime and the sha256 of the content. A file whose size, mtime and ctime are all unchanged is
taken as unchanged without being read; otherwise its content is hashed. So a same-size edit whose
mtime was put back is still found (putting the mtime back changes the ctime), and a copied or
touched but identical file costs one hash, not a recomputation.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
import torch

logger = logging.getLogger(__name__)

FORMAT_VERSION = 5
NUM_LEVELS = 3
#: How keyframe records are stored (module docstring).
Storage = Literal["compact", "exact"]
STORAGES = ("compact", "exact")
#: HDF5 1.8 object formats and later carry metadata checksums; capped at 1.10 for old readers.
LIBVER = ("v108", "v110")
RECORD_DATASETS = {
    "exact": (
        "point_index",
        "p3d",
        "hypercolumn",
        "global_descriptor",
        "lm_valid",
        *(f"features_{level}" for level in range(NUM_LEVELS)),
        *(f"confidences_{level}" for level in range(NUM_LEVELS)),
    ),
    "compact": (
        "point_index",
        "hypercolumn",
        "hypercolumn_scale",
        "global_descriptor",
        "lm_valid",
        *(f"features_{level}" for level in range(NUM_LEVELS)),
        "feature_scales",
        "confidences",
    ),
}
LAYOUT_DATASETS = ("basis", "points3D")
#: Largest int8 code of the compact storage, and the uint8 code of a confidence of 1.
INT8_MAX = 127
UINT8_MAX = 255
HEADER_DATASETS = ("names", "cameras", "R_cam_from_world", "t_cam_from_world",
                   "image_signatures", "global_descriptors")  # fmt: skip
_CHUNK = 1 << 22


class DamagedDatabaseError(ValueError):
    """A database file, or one keyframe record of it (``index``), fails its checks."""

    def __init__(self, path: str | Path, problem: str, index: int | None = None):
        self.path, self.problem, self.index = Path(path), problem, index
        where = str(path) if index is None else f"{path}, keyframe record {index}"
        super().__init__(f"{where}: {problem}")


def partial_path(path: str | Path) -> Path:
    """The file a build of ``path`` writes before it is renamed into place."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def file_signature(path: str | Path, known: Mapping | None = None) -> dict:
    """``{"size", "mtime_ns", "ctime_ns", "sha256"}`` of a file.

    The content is hashed unless ``known`` (an earlier signature of the same file) has the same
    size, mtime and ctime, in which case its sha256 is reused without reading the file.

    Raises:
        OSError: the file cannot be read (FileNotFoundError when it is absent).
    """
    stat = Path(path).stat()
    signature = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "ctime_ns": stat.st_ctime_ns}
    if known and "sha256" in known and all(known.get(k) == v for k, v in signature.items()):
        return {**signature, "sha256": known["sha256"]}
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            digest.update(chunk)
    return {**signature, "sha256": digest.hexdigest()}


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


def checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """CRC-32 over the names, dtypes, shapes and bytes of numeric arrays (sorted by name)."""
    crc = 0
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        crc = zlib.crc32(f"{name}:{array.dtype.str}:{array.shape}\n".encode(), crc)
        crc = zlib.crc32(array.reshape(-1).view(np.uint8), crc)
    return f"crc32:{crc:08x}"


def _text_bytes(values: Sequence[str]) -> np.ndarray:
    """Strings as one uint8 array for :func:`checksum`."""
    return np.frombuffer("\n".join(values).encode(), dtype=np.uint8)


def _strings(dataset) -> tuple[str, ...]:
    return tuple(v.decode() if isinstance(v, bytes) else str(v) for v in dataset[()])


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
        lm_valid: ``(N,)`` bool, the points whose features the LM may use (valid at every
            level; a subset when the database keeps every hypercolumn-valid point); None =
            all of them.
    """

    point_index: np.ndarray
    p3d: np.ndarray
    hypercolumn: np.ndarray
    features: tuple[np.ndarray, ...]
    confidences: tuple[np.ndarray, ...]
    global_descriptor: np.ndarray
    lm_valid: np.ndarray | None = None

    def arrays(self, dtype=np.float32) -> dict[str, np.ndarray]:
        """The record's datasets as stored (hypercolumn, features, confidences in ``dtype``)."""
        out = {
            "point_index": self.point_index.astype(np.int64, copy=False),
            "p3d": self.p3d.astype(np.float64, copy=False),
            "hypercolumn": self.hypercolumn.astype(dtype, copy=False),
            "global_descriptor": self.global_descriptor.astype(np.float32, copy=False),
            "lm_valid": (
                np.ones(len(self.p3d), dtype=bool)
                if self.lm_valid is None
                else self.lm_valid.astype(bool, copy=False)
            ),
        }
        for level in range(NUM_LEVELS):
            out[f"features_{level}"] = self.features[level].astype(dtype, copy=False)
            out[f"confidences_{level}"] = self.confidences[level].astype(dtype, copy=False)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> KeyframeRecord:
        return cls(
            point_index=arrays["point_index"],
            p3d=arrays["p3d"],
            hypercolumn=arrays["hypercolumn"],
            features=tuple(arrays[f"features_{level}"] for level in range(NUM_LEVELS)),
            confidences=tuple(arrays[f"confidences_{level}"] for level in range(NUM_LEVELS)),
            global_descriptor=arrays["global_descriptor"],
            lm_valid=arrays["lm_valid"],
        )


def quantize_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x (N, C)`` as int8 codes ``(N, C)`` and float32 scales ``(N,)`` with ``x ~ code * scale``
    (``scale = max|x_i| / 127`` per row, so ``|x - code * scale| <= scale / 2``; zero rows get a
    scale of 0)."""
    x = np.asarray(x, dtype=np.float32)
    scale = (np.abs(x).max(axis=1) if x.size else np.zeros(len(x))).astype(np.float32) / INT8_MAX
    safe = np.where(scale > 0, scale, 1.0).astype(np.float32)
    codes = np.clip(np.rint(x / safe[:, None]), -INT8_MAX, INT8_MAX).astype(np.int8)
    return codes, scale


def dequantize_rows(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The float32 values ``(N, C)`` of int8 ``codes (N, C)`` with ``scale (N,)``."""
    return codes.astype(np.float32) * scale[:, None]


@dataclass(frozen=True)
class CompactRecord:
    """A keyframe record of the compact storage, as stored (module docstring; N points).

    Attributes:
        point_index: ``(N,)`` int32 rows of the file's ``points3D``.
        hypercolumn: ``(N, d)`` int8 codes of the coordinates in the file's ``basis``;
            hypercolumn_scale: ``(N,)`` float32.
        features: per level, ``(N, C_l)`` int8 codes; feature_scales: ``(N, 3)`` float32.
        confidences: ``(N, 3)`` uint8, ``round(255 c)`` per level.
        global_descriptor: ``(D,)`` float32; lm_valid: ``(N,)`` bool.
    """

    point_index: np.ndarray
    hypercolumn: np.ndarray
    hypercolumn_scale: np.ndarray
    features: tuple[np.ndarray, ...]
    feature_scales: np.ndarray
    confidences: np.ndarray
    global_descriptor: np.ndarray
    lm_valid: np.ndarray

    @classmethod
    def encode(cls, record: KeyframeRecord, basis: np.ndarray) -> CompactRecord:
        """``record`` with its hypercolumns as coordinates in ``basis (Ch, d)``, quantised."""
        coordinates = np.asarray(record.hypercolumn, np.float32) @ basis
        hypercolumn, hypercolumn_scale = quantize_rows(coordinates)
        features, scales = zip(*(quantize_rows(f) for f in record.features))
        confidences = np.stack([np.asarray(c, np.float32) for c in record.confidences], axis=1)
        lm_valid = record.arrays()["lm_valid"]
        return cls(
            point_index=record.point_index.astype(np.int32),
            hypercolumn=hypercolumn,
            hypercolumn_scale=hypercolumn_scale,
            features=tuple(features),
            feature_scales=np.stack(scales, axis=1),
            confidences=np.rint(np.clip(confidences, 0, 1) * UINT8_MAX).astype(np.uint8),
            global_descriptor=record.global_descriptor.astype(np.float32),
            lm_valid=lm_valid,
        )

    def coordinates(self) -> np.ndarray:
        """``(N, d)`` float32 hypercolumn coordinates in the basis."""
        return dequantize_rows(self.hypercolumn, self.hypercolumn_scale)

    def feature_values(self, level: int) -> np.ndarray:
        """``(N, C_l)`` float32 features of ``level``, L2-normalised again after dequantising."""
        values = dequantize_rows(self.features[level], self.feature_scales[:, level])
        norm = np.linalg.norm(values, axis=1, keepdims=True)
        return values / np.where(norm > 0, norm, 1.0)

    def confidence_values(self, level: int) -> np.ndarray:
        """``(N,)`` float32 confidences of ``level``."""
        return self.confidences[:, level].astype(np.float32) / UINT8_MAX

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "point_index": self.point_index,
            "hypercolumn": self.hypercolumn,
            "hypercolumn_scale": self.hypercolumn_scale,
            "global_descriptor": self.global_descriptor,
            "lm_valid": self.lm_valid,
            "feature_scales": self.feature_scales,
            "confidences": self.confidences,
        }
        for level in range(NUM_LEVELS):
            out[f"features_{level}"] = self.features[level]
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> CompactRecord:
        return cls(
            features=tuple(arrays[f"features_{level}"] for level in range(NUM_LEVELS)),
            **{k: arrays[k] for k in RECORD_DATASETS["compact"] if not k.startswith("features_")},
        )


@dataclass(frozen=True)
class CompactLayout:
    """What the records of a compact database refer to: ``basis (Ch, d)`` float32 orthonormal
    and the model's ``points3D (P, 3)`` float64."""

    basis: np.ndarray
    points3D: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "basis": np.asarray(self.basis, np.float32),
            "points3D": np.asarray(self.points3D, np.float64),
        }


Record = KeyframeRecord | CompactRecord
_RECORD_TYPES = {"exact": KeyframeRecord, "compact": CompactRecord}


def _read_record(keyframes, path: Path, index: int, storage: Storage) -> tuple[Record, dict]:
    """Record ``index`` of a ``keyframes`` group and the signature of its image, verified."""
    try:
        group = keyframes[str(index)]
        if not group.attrs.get("complete"):
            raise DamagedDatabaseError(path, "incomplete record", index)
        arrays = {name: group[name][()] for name in RECORD_DATASETS[storage]}
        stored, image = str(group.attrs["checksum"]), json.loads(group.attrs["image"])
    except DamagedDatabaseError:
        raise
    except (KeyError, OSError, RuntimeError, TypeError, ValueError) as err:
        raise DamagedDatabaseError(
            path, f"unreadable record ({type(err).__name__}: {err})", index
        ) from err
    if checksum(arrays) != stored:
        raise DamagedDatabaseError(path, "checksum mismatch: its data changed after writing", index)
    return _RECORD_TYPES[storage].from_arrays(arrays), image


def _read_layout(file: h5py.File, path: Path) -> CompactLayout:
    """The verified :class:`CompactLayout` of an open compact database or partial build."""
    try:
        arrays = {name: file[name][()] for name in LAYOUT_DATASETS}
        stored = str(file.attrs["layout_checksum"])
    except (KeyError, OSError, RuntimeError, TypeError, ValueError) as err:
        raise DamagedDatabaseError(
            path, f"unreadable compact layout ({type(err).__name__}: {err})"
        ) from err
    if checksum(arrays) != stored:
        raise DamagedDatabaseError(path, "checksum mismatch of the compact layout (basis, points)")
    return CompactLayout(**arrays)


def read_fingerprint(path: str | Path) -> dict | None:
    """The fingerprint of a database file or partial build, None when absent or unreadable."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["fingerprint"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def _opened_layout(file: h5py.File, path: Path, storage: Storage) -> CompactLayout | None:
    """The layout of an opened compact file (None for the exact storage); a damaged one closes
    the file and raises :class:`DamagedDatabaseError`."""
    if storage != "compact":
        return None
    try:
        return _read_layout(file, path)
    except DamagedDatabaseError:
        file.close()
        raise


class _OpenFile:
    """``close()`` and the context manager of a class that holds an open ``h5py.File``."""

    file: h5py.File

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DatabaseWriter(_OpenFile):
    """Resumable writer of ``path`` through ``path.partial`` (see the module docstring).

    A partial build made for another fingerprint, or unreadable, is started again; its records
    that fail their checksum (the one being written when a build was killed) are dropped.

    Args:
        path: final database file.
        fingerprint: JSON-serialisable dict describing the inputs.
        model_signatures: ``{file name: file_signature}`` of the model files.
        names, cameras (M, 10), R_cam_from_world (M, 3, 3), t_cam_from_world (M, 3): keyframes.
        half: store hypercolumns and features as float16 (exact storage).
        layout: the compact storage: called for the :class:`CompactLayout` when a new partial
            build starts (a resumed one keeps its own); None = the exact storage.

    Attributes:
        images: ``{index: image signature}`` of the records written so far.
        layout: the :class:`CompactLayout` of a compact build, else None.
    """

    def __init__(
        self,
        path: str | Path,
        fingerprint: dict,
        model_signatures: dict,
        names: Sequence[str],
        cameras: np.ndarray,
        R_cam_from_world: np.ndarray,
        t_cam_from_world: np.ndarray,
        half: bool = False,
        layout: Callable[[], CompactLayout] | None = None,
    ):
        self.path, self.partial = Path(path), partial_path(path)
        self.storage: Storage = "exact" if layout is None else "compact"
        self.dtype = np.float16 if half else np.float32
        self.header = {
            "names": tuple(names),
            "cameras": np.asarray(cameras, np.float64),
            "R_cam_from_world": np.asarray(R_cam_from_world, np.float64),
            "t_cam_from_world": np.asarray(t_cam_from_world, np.float64),
        }
        self.model_signatures = model_signatures
        text = json.dumps(fingerprint, sort_keys=True)
        self.file, self.layout = self._open(json.loads(text))
        if "keyframes" not in self.file:
            self.file.attrs["format"] = FORMAT_VERSION
            self.file.attrs["storage"] = self.storage
            self.file.attrs["fingerprint"] = text
            self.file.attrs["complete"] = False
            if layout is not None:
                self.layout = layout()
                arrays = self.layout.arrays()
                for name, array in arrays.items():
                    self.file.create_dataset(name, data=array)
                self.file.attrs["layout_checksum"] = checksum(arrays)
            self.file.create_group("keyframes")
            self.file.flush()
        self.images: dict[int, dict] = {}
        for key in list(self.file["keyframes"]):
            try:
                self.images[int(key)] = _read_record(
                    self.file["keyframes"], self.partial, int(key), self.storage
                )[1]
            except DamagedDatabaseError as err:
                logger.info("%s: computing it again", err)
                self.discard(int(key))

    def _open(self, fingerprint: dict) -> tuple[h5py.File, CompactLayout | None]:
        """The partial build to resume (with its layout when compact) or a new one."""
        if self.partial.exists():
            found = read_fingerprint(self.partial)
            if found == fingerprint:
                try:
                    file = h5py.File(self.partial, "a", libver=LIBVER)
                except OSError as err:
                    found = f"unreadable ({err})"
                else:
                    try:
                        compact = self.storage == "compact"
                        return file, _read_layout(file, self.partial) if compact else None
                    except DamagedDatabaseError as err:
                        file.close()
                        found = err.problem
            logger.warning(
                "partial build %s %s: starting it again",
                self.partial,
                "was made for other inputs" if isinstance(found, dict) else found or "unreadable",
            )
            self.partial.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        return h5py.File(self.partial, "w", libver=LIBVER), None

    def discard(self, index: int) -> None:
        """Forget the record of keyframe ``index`` (its image changed, or it is damaged)."""
        self.images.pop(index, None)
        if str(index) in self.file["keyframes"]:
            del self.file["keyframes"][str(index)]

    def write(self, index: int, record: Record, image_signature: dict) -> None:
        """Write one keyframe record with the signature of its image and flush it to disk (a
        :class:`KeyframeRecord` is encoded for the compact storage; a :class:`CompactRecord`,
        copied from a file of the same layout, is written as it is)."""
        if self.layout is not None and isinstance(record, KeyframeRecord):
            record = CompactRecord.encode(record, self.layout.basis)
        assert isinstance(record, _RECORD_TYPES[self.storage]), "a record of the other storage"
        arrays = record.arrays() if self.layout is not None else record.arrays(self.dtype)
        self.discard(index)
        group = self.file["keyframes"].create_group(str(index))
        for name, array in arrays.items():
            group.create_dataset(name, data=array)
        group.attrs["image"] = json.dumps(image_signature, sort_keys=True)
        group.attrs["checksum"] = checksum(arrays)
        group.attrs["complete"] = True
        self.file.flush()
        self.images[index] = image_signature

    def finalize(self) -> Path:
        """Check every keyframe is there, write the file's arrays, rename into place."""
        num = len(self.header["names"])
        missing = set(range(num)) - set(self.images)
        if missing:
            raise RuntimeError(
                f"cannot finalize {self.path}: keyframes {sorted(missing)[:5]} missing"
            )
        keyframes = self.file["keyframes"]
        header = {
            **self.header,
            "image_signatures": tuple(
                json.dumps(self.images[i], sort_keys=True) for i in range(num)
            ),
            "global_descriptors": np.stack(
                [keyframes[str(i)]["global_descriptor"][()] for i in range(num)]
            ),
        }
        for name in HEADER_DATASETS:
            if name in self.file:
                del self.file[name]
            if name in ("names", "image_signatures"):
                data = np.array(header[name], dtype=object)
                self.file.create_dataset(name, data=data, dtype=h5py.string_dtype())
            else:
                self.file.create_dataset(name, data=header[name])
        self.file.attrs["model_signatures"] = json.dumps(self.model_signatures, sort_keys=True)
        self.file.attrs["checksum"] = checksum(_checksummed(header))
        self.file.attrs["complete"] = True
        self.file.close()
        os.replace(self.partial, self.path)
        return self.path


def share_path(path: str | Path, rank: int) -> Path:
    """``DB.h5.rank<r>``: rank ``rank`` of a multi-process build of ``path`` writes its share
    of the keyframes in the partial file of this path (a share is never finalized)."""
    path = Path(path)
    return path.with_name(f"{path.name}.rank{rank}")


class PartialBuild(_OpenFile):
    """Read access to the verified records of a partial build (one rank's share).

    Attributes:
        fingerprint: the inputs it was made for (see the module docstring), None if unreadable.
        images: ``{index: image signature}`` of its complete records.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.fingerprint = read_fingerprint(self.path)
        self.file = h5py.File(self.path, "r")
        self.storage: Storage = str(self.file.attrs.get("storage", "exact"))
        self.layout = _opened_layout(self.file, self.path, self.storage)
        keyframes = self.file["keyframes"] if "keyframes" in self.file else {}
        self.images = {
            int(key): json.loads(group.attrs["image"])
            for key, group in keyframes.items()
            if group.attrs.get("complete")
        }

    def record(self, index: int) -> Record:
        """The verified record of keyframe ``index`` (:class:`DamagedDatabaseError` if not)."""
        return _read_record(self.file["keyframes"], self.path, index, self.storage)[0]


def _checksummed(header: Mapping) -> dict[str, np.ndarray]:
    """The file's arrays as :func:`checksum` takes them (strings joined into bytes)."""
    out = {}
    for name in HEADER_DATASETS:
        value = header[name]
        out[name] = _text_bytes(value) if name in ("names", "image_signatures") else value
    return out


class DatabaseFile(_OpenFile):
    """Read access to a finished database file (keyframe records read and verified on demand).

    Attributes:
        fingerprint, model_signatures: dicts (see the module docstring).
        names (M,), cameras (M, 10), R_cam_from_world (M, 3, 3), t_cam_from_world (M, 3),
        global_descriptors (M, D), image_signatures: M dicts.
        storage: "exact" or "compact"; layout: the :class:`CompactLayout` of a compact file.

    Raises:
        FileNotFoundError: no file at ``path``.
        DamagedDatabaseError: not readable as a database, or its arrays fail their checksum.
        ValueError: a database of another format version, or an incomplete one.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"map database not found: {self.path}")
        try:
            self.file = h5py.File(self.path, "r")
            version, complete = self.file.attrs.get("format"), self.file.attrs.get("complete")
        except (OSError, KeyError, TypeError, ValueError) as err:
            raise DamagedDatabaseError(
                self.path, f"not a readable HDF5 map database ({err})"
            ) from err
        if version != FORMAT_VERSION or not complete:
            self.file.close()
            raise ValueError(
                f"{self.path} is not a complete map database of format {FORMAT_VERSION} "
                f"(format {version}, complete {complete})"
            )
        try:
            attrs = self.file.attrs
            self.fingerprint = json.loads(attrs["fingerprint"])
            self.model_signatures = json.loads(attrs["model_signatures"])
            stored = str(attrs["checksum"])
            header = {name: self.file[name] for name in HEADER_DATASETS}
            header = {
                name: _strings(data) if name in ("names", "image_signatures") else data[()]
                for name, data in header.items()
            }
            self.image_signatures = tuple(json.loads(s) for s in header["image_signatures"])
            self.storage: Storage = str(attrs["storage"])
            if self.storage not in STORAGES:
                raise ValueError(f"unknown storage {self.storage!r}")
        except (OSError, KeyError, RuntimeError, TypeError, ValueError) as err:
            self.file.close()
            raise DamagedDatabaseError(
                self.path, f"unreadable arrays ({type(err).__name__}: {err})"
            ) from err
        if checksum(_checksummed(header)) != stored:
            self.file.close()
            raise DamagedDatabaseError(self.path, "checksum mismatch of the file's arrays")
        self.names = header["names"]
        self.cameras = header["cameras"]
        self.R_cam_from_world = header["R_cam_from_world"]
        self.t_cam_from_world = header["t_cam_from_world"]
        self.global_descriptors = header["global_descriptors"]
        self.layout = _opened_layout(self.file, self.path, self.storage)

    def keyframe(self, index: int) -> Record:
        """The verified record of keyframe ``index`` (:class:`DamagedDatabaseError` if not): a
        :class:`KeyframeRecord` of the exact storage or a :class:`CompactRecord`."""
        if not 0 <= index < len(self.names):
            raise IndexError(f"{self.path} has {len(self.names)} keyframes, no index {index}")
        try:
            keyframes = self.file["keyframes"]
        except (KeyError, OSError, RuntimeError) as err:
            raise DamagedDatabaseError(self.path, f"unreadable keyframes ({err})", index) from err
        return _read_record(keyframes, self.path, index, self.storage)[0]

    def keyframe_points(self, index: int) -> np.ndarray:
        """``(N, 3)`` float64 world points of keyframe ``index`` (its other arrays unread)."""
        group = self.file["keyframes"][str(index)]
        if self.layout is None:
            return group["p3d"][()]
        return self.layout.points3D[group["point_index"][()]]
