"""Text lists of the hloc / visuallocalization.net conventions.

- Query lists (``queries_with_intrinsics.txt``): one line per query, ``name MODEL W H params...``
  with the COLMAP camera model and its parameters in COLMAP's pixel convention (the +0.5 shift is
  removed only when a :class:`~dran_lightning.geometry.Camera` is built from the entry).
- Pose files (``POSES.txt``, ``gt_poses.txt``): one line per image, ``name qw qx qy qz tx ty tz``,
  world-to-camera (``x_cam = R(q) x_world + t``), Hamilton quaternion with the scalar first.
- Pairs files (hloc retrieval, ``pairs-query-netvlad50.txt``): one line ``query db`` per pair, the
  pairs of a query in order of decreasing similarity.

Empty lines and lines starting with ``#`` are skipped. Malformed lines raise ``ValueError`` with
the file name and the line number.
"""

from __future__ import annotations

import glob
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class QueryEntry:
    """One line of a query list.

    Attributes:
        name: image name relative to the image root (e.g. ``query/night/0003.png``).
        model: COLMAP camera model name (e.g. ``PINHOLE``).
        width, height: image size in pixels.
        params: ``(P,)`` float64 COLMAP camera parameters (pixel centre at +0.5).
    """

    name: str
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def camera(self):
        """The entry as a :class:`~dran_lightning.geometry.Camera` (our pixel convention)."""
        from dran_lightning.geometry import Camera

        return Camera.from_model(self.model, self.width, self.height, list(self.params))

    @property
    def condition(self) -> str:
        """The directory part of the name (``query/night`` for ``query/night/0003.png``)."""
        return condition_of(self.name)


def condition_of(name: str) -> str:
    """The directory part of an image name (``""`` at the top level)."""
    head, sep, _ = name.rpartition("/")
    return head if sep else ""


def _data_lines(path: Path) -> Iterable[tuple[int, list[str]]]:
    if not path.is_file():
        raise FileNotFoundError(f"list file not found: {path}")
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            stripped = line.strip()
            if stripped and not stripped.startswith("#"):
                yield lineno, stripped.split()


def read_query_list(path: str | Path) -> list[QueryEntry]:
    """Parse an hloc query list ``name MODEL W H params...``.

    The camera model is validated by building its :class:`Camera` (unknown model or wrong number of
    parameters is an error naming the line). Duplicate names are rejected.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a malformed line (``<path>:<line>: ...``) or an empty list.
    """
    path = Path(path)
    entries: list[QueryEntry] = []
    seen: dict[str, int] = {}
    for lineno, tokens in _data_lines(path):
        where = f"{path}:{lineno}"
        if len(tokens) < 5:
            raise ValueError(
                f"{where}: expected 'name MODEL W H params...', got {len(tokens)} fields: "
                f"{' '.join(tokens)!r}"
            )
        name, model = tokens[0], tokens[1].upper()
        try:
            width, height = int(tokens[2]), int(tokens[3])
            params = tuple(float(v) for v in tokens[4:])
        except ValueError as err:
            raise ValueError(
                f"{where}: width/height must be integers and params numbers ({err})"
            ) from err
        if width <= 0 or height <= 0:
            raise ValueError(f"{where}: image size must be positive, got {width}x{height}")
        if not all(np.isfinite(params)):
            raise ValueError(f"{where}: camera parameters must be finite, got {params}")
        if name in seen:
            raise ValueError(f"{where}: query {name!r} already listed on line {seen[name]}")
        entry = QueryEntry(name, model, width, height, params)
        try:
            entry.camera()
        except ValueError as err:
            raise ValueError(f"{where}: invalid camera for {name!r}: {err}") from err
        seen[name] = lineno
        entries.append(entry)
    if not entries:
        raise ValueError(f"query list {path} has no entries")
    return entries


def read_query_lists(patterns: Iterable[str | Path]) -> list[QueryEntry]:
    """The entries of several query lists, each given as a path or a glob pattern (files in
    sorted order), in the order given.

    Raises:
        FileNotFoundError: a pattern that matches no file.
        ValueError: a malformed list, or a query listed in two lists (both named).
    """
    entries: list[QueryEntry] = []
    source: dict[str, Path] = {}
    for pattern in patterns:
        text = str(pattern)
        paths = sorted(Path(p) for p in glob.glob(text)) if glob.has_magic(text) else [Path(text)]
        if not paths:
            raise FileNotFoundError(f"no query list matches {text}")
        for path in paths:
            for entry in read_query_list(path):
                if entry.name in source:
                    raise ValueError(
                        f"query {entry.name!r} is listed in {source[entry.name]} and in {path}"
                    )
                source[entry.name] = path
                entries.append(entry)
    return entries


def write_query_list(path: str | Path, entries: Iterable[QueryEntry]) -> None:
    """Write entries as ``name MODEL W H params...`` lines (``repr`` precision)."""
    lines = [
        " ".join(
            [e.name, e.model, str(e.width), str(e.height), *(repr(float(p)) for p in e.params)]
        )
        for e in entries
    ]
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def normalize_qvec(qvec_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion with ``qw >= 0``; ``(..., 4)`` wxyz in and out (float64)."""
    q = np.asarray(qvec_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def read_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Parse a pose file ``name qw qx qy qz tx ty tz`` (world-to-camera).

    Returns:
        ``{name: (qvec_wxyz (4,), tvec (3,))}`` in file order, float64, unit quaternions, qw >= 0.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a malformed line (with its number), a zero quaternion or a duplicate name.
    """
    path = Path(path)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for lineno, tokens in _data_lines(path):
        where = f"{path}:{lineno}"
        if len(tokens) != 8:
            raise ValueError(
                f"{where}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(tokens)}"
            )
        try:
            values = np.array([float(v) for v in tokens[1:]], dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"{where}: pose values must be numbers ({err})") from err
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{where}: pose values must be finite, got {tokens[1:]}")
        if np.linalg.norm(values[:4]) < 1e-12:
            raise ValueError(f"{where}: zero quaternion for {tokens[0]!r}")
        if tokens[0] in poses:
            raise ValueError(f"{where}: duplicate pose for {tokens[0]!r}")
        poses[tokens[0]] = (normalize_qvec(values[:4]), values[4:])
    return poses


def pose_line(name: str, qvec: np.ndarray, tvec: np.ndarray) -> str:
    """One pose-file line (newline included): unit quaternion, ``qw >= 0``, ``repr`` precision."""
    if " " in name:
        raise ValueError(f"image names cannot contain spaces in a pose file: {name!r}")
    values = [*normalize_qvec(qvec).tolist(), *np.asarray(tvec, dtype=np.float64).tolist()]
    return " ".join([name, *(repr(float(v)) for v in values)]) + "\n"


def write_poses(path: str | Path, poses: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write ``{name: (qvec_wxyz (4,), tvec (3,))}`` as :func:`pose_line` lines.

    The file is written to a temporary name and renamed, so a crash never leaves half a file.
    """
    path = Path(path)
    lines = [pose_line(name, qvec, tvec) for name, (qvec, tvec) in poses.items()]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(lines), encoding="utf-8")
    tmp.replace(path)


def read_pairs(path: str | Path) -> dict[str, list[str]]:
    """Parse a pairs file: ``{query: [db names in file order]}`` in the order queries appear.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line without exactly two names (with its number), a repeated pair, or no
            pair at all.
    """
    path = Path(path)
    pairs: dict[str, list[str]] = {}
    seen: set[tuple[str, str]] = set()
    for lineno, tokens in _data_lines(path):
        if len(tokens) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'query db' (2 names), got {len(tokens)}")
        if tuple(tokens) in seen:
            raise ValueError(f"{path}:{lineno}: pair {tokens[0]} {tokens[1]} listed twice")
        seen.add(tuple(tokens))
        pairs.setdefault(tokens[0], []).append(tokens[1])
    if not pairs:
        raise ValueError(f"pairs file {path} has no pairs")
    return pairs


def pair_lines(query: str, db_names: Iterable[str]) -> str:
    """The ``query db`` lines of one query (its candidates in order)."""
    return "".join(f"{query} {name}\n" for name in db_names)
