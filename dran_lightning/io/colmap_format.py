"""Structure checks of COLMAP model files, run before pycolmap reads them.

pycolmap's readers trust the counts inside a file: a truncated or overwritten ``points3D.bin``
makes it read past the end, allocate for a garbage track length (gigabytes) or fail far from the
cause. :func:`check_model_files` walks the files the way COLMAP reads them, without allocating
for any count it finds, and raises ``ValueError`` naming the file and the first inconsistency:
a count that the rest of the file cannot hold, a record cut by the end of the file, bytes after
the last record, an unknown camera model or parameter count, an image whose camera is not in
``cameras``, a text line with the wrong number of fields (with its line number). The binary
walk is one pass of Python over the records, reading only their counts and lengths.

Binary layouts (little endian; the counts are the ``u64`` at the start of each file)::

    cameras.bin   per camera: u32 id, i32 model, u64 width, u64 height, f64 params[model]
    images.bin    per image: u32 id, f64 qvec[4], f64 tvec[3], u32 camera id, name NUL-ended,
                  u64 n, then n x (f64 x, f64 y, u64 point3D id)
    points3D.bin  per point: u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 n, n x (u32, u32)
    rigs.bin      per rig: u32 id, u32 n sensors, [i32 type, u32 id] if n > 0, then n - 1 x
                  (i32 type, u32 id, u8 has pose, [f64 pose[7]] if it has one)
    frames.bin    per frame: u32 id, u32 rig id, f64 pose[7], u32 n, n x (i32, u32, u64)
"""

from __future__ import annotations

import functools
import mmap
import struct
from pathlib import Path

_U32, _U64, _I32 = struct.Struct("<I"), struct.Struct("<Q"), struct.Struct("<i")


@functools.cache
def camera_model_params() -> dict[int | str, int]:
    """Number of parameters per COLMAP camera model, by id and by name (from pycolmap)."""
    import pycolmap

    counts: dict[int | str, int] = {}
    for name, model_id in pycolmap.CameraModelId.__members__.items():
        if int(model_id) >= 0:
            camera = pycolmap.Camera.create_from_model_id(0, model_id, 1.0, 1, 1)
            counts[int(model_id)] = counts[name] = len(camera.params)
    return counts


class _Binary:
    """Bounds-checked reading of one binary model file (memory-mapped)."""

    def __init__(self, path: Path, file):
        self.path, self.pos = path, 0
        self.size = path.stat().st_size
        if self.size == 0:
            raise ValueError(f"{path}: empty file")
        self.data = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ)

    def fail(self, problem: str) -> ValueError:
        return ValueError(f"{self.path}: {problem}")

    def need(self, nbytes: int, what: str) -> int:
        """Skip ``nbytes`` of ``what``; returns where they start."""
        start, self.pos = self.pos, self.pos + nbytes
        if self.pos > self.size:
            raise self.fail(
                f"truncated: {what} needs bytes {start} to {self.pos}, the file has {self.size}"
            )
        return start

    def u32(self, what: str) -> int:
        return _U32.unpack_from(self.data, self.need(4, what))[0]

    def i32(self, what: str) -> int:
        return _I32.unpack_from(self.data, self.need(4, what))[0]

    def u64(self, what: str) -> int:
        return _U64.unpack_from(self.data, self.need(8, what))[0]

    def count(self, what: str, min_bytes: int) -> int:
        """The record count at the start of the file, checked against the file size."""
        n = self.u64(f"the number of {what}")
        if n * min_bytes > self.size - self.pos:
            raise self.fail(
                f"announces {n} {what} (at least {n * min_bytes} bytes), but only "
                f"{self.size - self.pos} bytes follow: truncated or overwritten"
            )
        return n

    def end(self) -> None:
        if self.pos != self.size:
            raise self.fail(f"{self.size - self.pos} bytes after the last record")


def _walk_binary(path: Path, walk) -> object:
    with open(path, "rb") as file:
        reader = _Binary(path, file)
        try:
            result = walk(reader)
            reader.end()
        finally:
            reader.data.close()
    return result


def _cameras_bin(r: _Binary) -> set[int]:
    params, ids = camera_model_params(), set()
    for i in range(r.count("cameras", 24)):
        ids.add(r.u32(f"camera {i}"))
        model = r.i32(f"camera {i}")
        if model not in params:
            raise r.fail(f"camera {i} has the unknown camera model id {model}")
        r.need(16 + 8 * params[model], f"camera {i}")
    return ids


def _images_bin(r: _Binary) -> set[int]:
    camera_ids = set()
    for i in range(r.count("images", 73)):
        r.need(60, f"image {i}")
        camera_ids.add(r.u32(f"image {i}"))
        end = r.data.find(b"\0", r.pos)
        if end < 0:
            raise r.fail(f"truncated: the name of image {i} has no end")
        r.pos = end + 1
        r.need(24 * r.u64(f"image {i}"), f"the 2D points of image {i}")
    return camera_ids


def _points3D_bin(r: _Binary) -> None:
    data, unpack, size = r.data, _U64.unpack_from, r.size
    num, pos = r.count("points", 51), r.pos
    for i in range(num):
        if pos + 51 > size:
            r.pos = pos
            r.need(51, f"point {i}")
        pos += 51 + 8 * unpack(data, pos + 43)[0]
        if pos > size:
            raise r.fail(f"truncated: the track of point {i} ends at byte {pos} of {size}")
    r.pos = pos


def _rigs_bin(r: _Binary) -> None:
    for i in range(r.count("rigs", 8)):
        r.need(4, f"rig {i}")
        sensors = r.u32(f"rig {i}")
        if sensors > 0:
            r.need(8, f"rig {i}")
        for _ in range(max(sensors - 1, 0)):
            r.need(8, f"rig {i}")
            if r.data[r.need(1, f"rig {i}")]:
                r.need(56, f"rig {i}")


def _frames_bin(r: _Binary) -> None:
    for i in range(r.count("frames", 68)):
        r.need(64, f"frame {i}")
        r.need(16 * r.u32(f"frame {i}"), f"the data of frame {i}")


def _raw_lines(path: Path):
    """``(line number, line)`` of a text file; ValueError naming it when it is not text."""
    try:
        with open(path, encoding="utf-8") as f:
            yield from enumerate(f, start=1)
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text file ({err.reason})") from None


def _text_lines(path: Path):
    """``(line number, fields)`` of the data lines (comments and blank lines skipped)."""
    for lineno, line in _raw_lines(path):
        fields = line.split()
        if fields and not fields[0].startswith("#"):
            yield lineno, fields


def _int(path: Path, lineno: int, token: str, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise ValueError(f"{path}:{lineno}: {what} must be an integer, got {token!r}") from None


def _cameras_txt(path: Path) -> set[int]:
    params, ids = camera_model_params(), set()
    for lineno, fields in _text_lines(path):
        if len(fields) < 4 or fields[1] not in params:
            raise ValueError(
                f"{path}:{lineno}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]' with a "
                f"COLMAP model, got {' '.join(fields[:5])!r}"
            )
        if len(fields) - 4 != params[fields[1]]:
            raise ValueError(
                f"{path}:{lineno}: camera model {fields[1]} has {params[fields[1]]} parameters, "
                f"the line has {len(fields) - 4}"
            )
        ids.add(_int(path, lineno, fields[0], "CAMERA_ID"))
    return ids


def _images_txt(path: Path) -> set[int]:
    camera_ids = set()
    # COLMAP's reader: a data line, then the very next line holds its 2D points (may be empty).
    lines = _raw_lines(path)
    for lineno, line in lines:
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 10:
            raise ValueError(
                f"{path}:{lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', "
                f"got {len(fields)} fields"
            )
        camera_ids.add(_int(path, lineno, fields[8], "CAMERA_ID"))
        points = next(lines, None)
        if points is None:
            raise ValueError(f"{path}:{lineno}: truncated: image {fields[0]} has no points line")
        if len(points[1].split()) % 3:
            raise ValueError(
                f"{path}:{points[0]}: the 2D points of image {fields[0]} are not "
                "(X, Y, POINT3D_ID) triples"
            )
    return camera_ids


def _points3D_txt(path: Path) -> None:
    for lineno, fields in _text_lines(path):
        if len(fields) < 8 or (len(fields) - 8) % 2:
            raise ValueError(
                f"{path}:{lineno}: expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID, "
                f"POINT2D_IDX) pairs, got {len(fields)} fields"
            )


def _rigs_txt(path: Path) -> None:
    for lineno, fields in _text_lines(path):
        sensors = _int(path, lineno, fields[1], "NUM_SENSORS") if len(fields) > 1 else -1
        pos = 4 if sensors > 0 else 2
        for _ in range(max(sensors - 1, 0)):
            pos += 3 + (7 if pos + 2 < len(fields) and fields[pos + 2] == "1" else 0)
        if sensors < 0 or pos != len(fields):
            raise ValueError(f"{path}:{lineno}: the rig's fields do not match its sensors")


def _frames_txt(path: Path) -> None:
    for lineno, fields in _text_lines(path):
        num = _int(path, lineno, fields[9], "NUM_DATA_IDS") if len(fields) > 9 else -1
        if num < 0 or len(fields) != 10 + 3 * num:
            raise ValueError(f"{path}:{lineno}: the frame's fields do not match its data ids")


def check_model_files(path: str | Path) -> None:
    """Check the structure of the COLMAP model in ``path`` as pycolmap will read it (the binary
    files when ``cameras``, ``images`` and ``points3D`` are all ``.bin``, else the text files).

    Raises:
        ValueError: the first inconsistency, naming the file (and the line of a text file).
    """
    path = Path(path)
    binary = all((path / f"{stem}.bin").is_file() for stem in ("cameras", "images", "points3D"))
    if binary:
        cameras = _walk_binary(path / "cameras.bin", _cameras_bin)
        used = _walk_binary(path / "images.bin", _images_bin)
        _walk_binary(path / "points3D.bin", _points3D_bin)
        for stem, walk in (("rigs", _rigs_bin), ("frames", _frames_bin)):
            if (path / f"{stem}.bin").is_file():
                _walk_binary(path / f"{stem}.bin", walk)
        images = path / "images.bin"
    else:
        cameras = _cameras_txt(path / "cameras.txt")
        used = _images_txt(path / "images.txt")
        _points3D_txt(path / "points3D.txt")
        for stem, walk in (("rigs", _rigs_txt), ("frames", _frames_txt)):
            if (path / f"{stem}.txt").is_file():
                walk(path / f"{stem}.txt")
        images = path / "images.txt"
    unknown = sorted(used - cameras)
    if unknown:
        raise ValueError(f"{images}: images refer to cameras {unknown[:5]} absent from the model")
