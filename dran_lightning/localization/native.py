"""Compiled row passes of the bfloat16 matching on the CPU (``rowpass.c``), optional.

After a bfloat16 correlation block, matching reduces every row: its first maximum, the counts of
the ratio test and, when screening, the float32 rescoring of the cells that can reach the peak
(:mod:`.matching`). In torch each of these is a pass over the block of its own (and the screen
needs a top-k); the compiled passes do them row by row while the row is in the cache, on
``torch.get_num_threads()`` threads: about 3x faster, a second less per 1024x768 query when
screening (float32) and half a second with the bf16 correlation.

The C source has no Python or torch headers: it is built once with the system C compiler
(``$CC``, else ``cc``; ``-O3 -march=native``, no floating-point contraction, so every threshold
rounds like the float32 tensor arithmetic it replaces) into ``$XDG_CACHE_HOME/dran_lightning``
(``~/.cache`` by default), under a name that hashes the source, the flags and the CPU, and is
loaded with ctypes. Without a compiler, on other devices, or with ``DRAN_NATIVE=0``, matching
runs its torch passes, which give the same decisions (tests check both).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch
from torch import Tensor

logger = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("rowpass.c")
FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC", "-pthread")
_i64, _ptr = ctypes.c_int64, ctypes.c_void_p


def _cpu_signature() -> str:
    """What -march=native depends on: the machine and, on Linux, the CPU's feature flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        flags = next((line for line in lines if line.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    return f"{platform.machine()} {platform.processor()} {flags}"


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dran_lightning"


def _compile(compiler: str, target: Path) -> None:
    """Build into a temporary file beside ``target``, then rename: atomic for other processes,
    and a new file for those that have the old one loaded (rewriting a loaded library in place
    crashes them); without ``-march=native`` when the compiler refuses it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        for arch in (("-march=native",), ()):
            cmd = [compiler, *arch, *FLAGS, str(SOURCE), "-o", tmp]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if done.returncode == 0:
                os.replace(tmp, target)
                return
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr.strip()}")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def built_path(compiler: str) -> Path:
    """Where the library built by ``compiler`` for this source, these flags and this CPU lives."""
    key = hashlib.sha256(
        "\n".join([SOURCE.read_text(), compiler, *FLAGS, _cpu_signature()]).encode()
    ).hexdigest()[:16]
    return _cache_dir() / f"rowpass-{key}.so"


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled passes (built at the first call), or None where they are unavailable."""
    if os.environ.get("DRAN_NATIVE", "1") == "0":
        return None
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        logger.warning("no C compiler found: matching uses its torch passes (slower on the CPU)")
        return None
    target = built_path(compiler)
    try:
        if not target.exists():
            _compile(compiler, target)
        try:
            lib = ctypes.CDLL(str(target))
        except OSError:  # a damaged cache file: build it again, once
            _compile(compiler, target)
            lib = ctypes.CDLL(str(target))
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        logger.warning(
            "compiled row passes unavailable (%s); matching uses its torch passes. Set CC to a "
            "C compiler or XDG_CACHE_HOME to a writable directory to build them",
            err,
        )
        return None
    lib.dran_bf16_rows.argtypes = [_ptr, _i64, _i64, _i64, ctypes.c_float, _i64]
    lib.dran_bf16_rows.argtypes += [_ptr, _ptr, _ptr, ctypes.c_int]
    lib.dran_screen_rows.argtypes = [_ptr, _i64, _i64, _i64, ctypes.c_float, _i64]
    lib.dran_screen_rows.argtypes += [_ptr, _i64, _ptr, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _ptr]
    lib.dran_screen_rows.argtypes += [ctypes.c_int]
    lib.dran_bf16_rows.restype = lib.dran_screen_rows.restype = None
    return lib


def usable(sim: Tensor) -> bool:
    """Whether the compiled passes can reduce this similarity block."""
    return (
        sim.device.type == "cpu"
        and sim.dtype == torch.bfloat16
        and sim.ndim == 2
        and sim.stride(1) == 1
        and sim.shape[1] > 0
        and library() is not None
    )


def _outputs(rows: int) -> tuple[Tensor, Tensor, Tensor]:
    return (
        torch.empty(rows, dtype=torch.float32),
        torch.empty(rows, dtype=torch.int64),
        torch.empty(rows, dtype=torch.bool),
    )


def bf16_rows(sim: Tensor, k: int, ratio2: float) -> tuple[Tensor, Tensor, Tensor]:
    """Best value (float32), first best cell and ``count(sim > ratio2 * best) < k`` per row."""
    best, cell, passed = _outputs(len(sim))
    if len(sim):
        library().dran_bf16_rows(
            sim.data_ptr(), len(sim), sim.shape[1], sim.stride(0), ratio2, k,
            best.data_ptr(), cell.data_ptr(), passed.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
    return best, cell, passed


def screen_rows(
    r: Tensor, sim: Tensor, q_t: Tensor, err: Tensor, k: int, ratio2: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``matching._screened_rows`` of the bf16 block ``sim`` (rows ``r``, cells ``q_t``, float32
    with contiguous rows; ``err`` the bound per row): best, cell, passed, undecided."""
    if {r.dtype, q_t.dtype} != {torch.float32} or r.stride(1) != 1 or q_t.stride(1) != 1:
        raise ValueError("screen_rows needs float32 rows and cells with contiguous rows")
    best, cell, passed = _outputs(len(sim))
    undecided = torch.empty_like(passed)
    err = err.float().contiguous()
    if len(sim):
        library().dran_screen_rows(
            sim.data_ptr(), len(sim), sim.shape[1], sim.stride(0), ratio2, k,
            r.data_ptr(), r.stride(0), q_t.data_ptr(), q_t.stride(0), r.shape[1],
            err.data_ptr(), best.data_ptr(), cell.data_ptr(), passed.data_ptr(),
            undecided.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
    return best, cell, passed, undecided
