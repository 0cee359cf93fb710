"""An exclusive lock file between processes that build the same file (POSIX ``flock``).

:class:`BuildLock` guards the build of one output (a map database): the first process takes the
lock on ``<output>.lock`` and builds, the others wait until it is released and then find the
output built. The lock belongs to an open file description, so the system releases it when its
holder exits for any reason (even SIGKILL): a lock file left on disk is never stale, and it is
not removed (removing it would let a waiting process and a new one hold two different locks).

A waiting process gives up with :class:`TimeoutError` only when the holder has made no visible
progress for ``timeout`` seconds: progress is any change of the files given as ``progress``
(size or modification time), so a long build that keeps writing is waited for to its end.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Sequence
from pathlib import Path

logger = logging.getLogger(__name__)


def _stamp(paths: Sequence[Path]) -> tuple:
    """What changes when the holder writes: (size, mtime_ns) of each path, None when absent."""
    stamps = []
    for path in paths:
        try:
            stat = path.stat()
            stamps.append((stat.st_size, stat.st_mtime_ns))
        except OSError:
            stamps.append(None)
    return tuple(stamps)


class BuildLock:
    """``with BuildLock(lock_path, timeout, progress=(partial, output)):`` (see the module doc).

    Args:
        path: the lock file (created with its folder when absent).
        timeout: seconds without progress of the holder after which waiting fails.
        progress: files the holder writes while it works.
        poll: seconds between two attempts.

    Raises:
        TimeoutError: naming the lock file, the holder and the seconds waited.
        OSError: the lock file cannot be created (e.g. a read-only folder).
    """

    def __init__(
        self,
        path: str | Path,
        timeout: float,
        progress: Sequence[str | Path] = (),
        poll: float = 0.2,
    ):
        self.path = Path(path)
        self.timeout = float(timeout)
        self.progress = tuple(Path(p) for p in progress)
        self.poll = poll
        self._fd: int | None = None

    def _holder(self) -> str:
        try:
            text = self.path.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError):
            text = ""
        return text or "another process"

    def acquire(self) -> None:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        start = last_change = time.monotonic()
        stamp, warned = _stamp(self.progress), False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                pass
            now = time.monotonic()
            if not warned:
                what = self.progress[-1] if self.progress else self.path
                logger.warning(
                    "%s is being built by %s (lock file %s): waiting for it",
                    what,
                    self._holder(),
                    self.path,
                )
                warned = True
            current = _stamp(self.progress)
            if current != stamp:
                stamp, last_change = current, now
            elif now - last_change > self.timeout:
                holder = self._holder()
                os.close(fd)
                raise TimeoutError(
                    f"{self.path}: {holder} holds this lock and has written nothing for "
                    f"{now - last_change:.0f} s (waited {now - start:.0f} s in all); stop that "
                    "process or wait for it, then run again (the lock is released when its "
                    "holder exits)"
                )
            time.sleep(self.poll)
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} on {socket.gethostname()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            import fcntl

            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> BuildLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
