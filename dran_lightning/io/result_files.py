"""Localization outputs written as the queries finish, so that an interrupted run keeps its work.

:class:`ResultFiles` appends to up to three files and flushes them after every query:

- the pose file (``name qw qx qy qz tx ty tz``, one line per query that has a pose);
- a JSON-lines log (one record per query, failures included), optional;
- an hloc pairs file of the retrieval (``query db`` lines), optional.

With ``resume=True`` the files are kept and the queries already there are reported in
:attr:`ResultFiles.done`: the names of the log when there is one (a failed query counts as done),
else those of the pose file (a failed query runs again). A line cut short by a kill is dropped, and
pose lines of queries the log does not have are dropped too (the log is written last), so the
files agree. Every path is checked before the first query (a directory, a parent that is a file,
no permission: ``ValueError`` naming the path).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .lists import pair_lines, pose_line


def _check_writable(path: Path) -> None:
    if path.is_dir():
        raise ValueError(f"output {path} is a directory, not a file")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"output {path}: {parent} is a file, not a directory")
            break
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8"):
            pass
    except OSError as err:
        raise ValueError(f"cannot write the output {path}: {err.strerror or err}") from None


def _complete_lines(path: Path) -> list[str]:
    """The complete lines of ``path`` (a last line without its newline is a cut-off write)."""
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    return [line for line in lines if line.endswith("\n")]


class ResultFiles:
    """Pose file, JSONL log and pairs file of a localization run (see the module docstring).

    Args:
        poses: the pose file; log: the JSONL log or None; pairs: the pairs file or None.
        resume: keep what the files hold and report it in :attr:`done`; else start them empty.
    """

    def __init__(
        self,
        poses: str | Path,
        log: str | Path | None = None,
        pairs: str | Path | None = None,
        resume: bool = False,
    ):
        self.paths = {
            "poses": Path(poses),
            "log": None if log is None else Path(log),
            "pairs": None if pairs is None else Path(pairs),
        }
        paths = [p for p in self.paths.values() if p is not None]
        if len(set(paths)) != len(paths):
            raise ValueError(f"the output files must differ, got {', '.join(map(str, paths))}")
        for path in paths:
            _check_writable(path)
        self.done: set[str] = set()
        kept = self._resume() if resume else {}
        self._files = {}
        for kind, path in self.paths.items():
            if path is not None:
                self._files[kind] = open(path, "w", encoding="utf-8")
                self._files[kind].writelines(kept.get(kind, []))
                self._files[kind].flush()

    def _resume(self) -> dict[str, list[str]]:
        """The lines to keep per file, and :attr:`done` (see the module docstring)."""
        kept = {kind: _complete_lines(path) for kind, path in self.paths.items() if path}
        if "log" in kept:
            self.done = {json.loads(line)["name"] for line in kept["log"]}
            kept["poses"] = [line for line in kept["poses"] if line.split()[0] in self.done]
            if "pairs" in kept:
                kept["pairs"] = [line for line in kept["pairs"] if line.split()[0] in self.done]
        else:
            self.done = {line.split()[0] for line in kept["poses"]}
        return kept

    def add(
        self,
        name: str,
        pose: tuple[np.ndarray, np.ndarray] | None,
        record: dict | None = None,
        pairs: Iterable[str] = (),
    ) -> None:
        """Append one query: its pose (``(qvec_wxyz, tvec)`` or None), its log record and its
        retrieved keyframe names, and flush."""
        if "poses" in self._files and pose is not None:
            self._files["poses"].write(pose_line(name, *pose))
        if "pairs" in self._files:
            self._files["pairs"].write(pair_lines(name, pairs))
        if "log" in self._files:
            self._files["log"].write(json.dumps(record if record is not None else {"name": name}))
            self._files["log"].write("\n")
        for file in self._files.values():
            file.flush()
        self.done.add(name)

    def close(self) -> None:
        for file in self._files.values():
            file.close()

    def __enter__(self) -> ResultFiles:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
