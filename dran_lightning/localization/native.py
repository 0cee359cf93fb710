"""Compiled row passes of matching on the CPU (``rowpass.c``), optional.

After a correlation block, matching reduces every row: its first maximum, the counts of the ratio
test and, when screening, the float32 rescoring of the cells that can reach the peak and of the
band of cells that decides a row the bound leaves open (:mod:`.matching`). In torch each of
these is a pass over the block of its own; the compiled passes do them row by row while the row
is in the cache, on ``torch.get_num_threads()`` threads, without the GIL.

``rowpass.c`` is an ordinary extension module, ``dran_lightning.localization._rowpass``, built
when the package is installed (``setup.py``, optional: an install without a C compiler skips it)
and imported like any module: nothing is compiled or loaded from elsewhere at run time. Without
it, on other devices, or with ``DRAN_NATIVE=0``, matching runs its torch passes, which take the
same decisions (tests check both). Every shape, dtype and stride is checked here before a
pointer reaches the C code.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

try:
    from . import _rowpass
except ImportError:  # installed without a C compiler
    _rowpass = None

NATIVE_ENV = "DRAN_NATIVE"


def available() -> bool:
    """Whether the extension is built and not disabled by ``DRAN_NATIVE=0``."""
    return _rowpass is not None and os.environ.get(NATIVE_ENV, "1") != "0"


def isa() -> str | None:
    """The ISA the compiled passes of this process run (``avx512``, ``avx2`` or ``baseline``:
    the best the CPU has, at most what ``ATEN_CPU_CAPABILITY`` allows, as torch), or None."""
    return _rowpass.isa() if available() else None


def status() -> str:
    """A few words for a run summary."""
    if _rowpass is None:
        return "torch row passes (the compiled extension was not built at install)"
    return f"compiled row passes ({isa()})" if available() else f"torch row passes ({NATIVE_ENV}=0)"


def usable(sim: Tensor) -> bool:
    """Whether the compiled passes can reduce this similarity block ``(n, hw)``."""
    return (
        sim.device.type == "cpu"
        and sim.dtype in (torch.bfloat16, torch.float32)
        and sim.ndim == 2
        and sim.stride(1) == 1
        and sim.shape[1] > 0
        and available()
    )


def _check(name: str, x: Tensor, shape: tuple[int, ...], dtype: torch.dtype) -> None:
    if x.device.type != "cpu" or x.dtype != dtype or tuple(x.shape) != shape:
        raise ValueError(
            f"{name} must be a CPU {dtype} tensor of shape {shape}, "
            f"got {x.dtype} {tuple(x.shape)} on {x.device}"
        )
    if x.ndim and x.stride(-1) != 1:
        raise ValueError(f"{name} must have contiguous rows, got strides {x.stride()}")


def _check_block(sim: Tensor) -> None:
    if not usable(sim):
        raise ValueError(
            f"the compiled passes cannot read this block ({sim.dtype} {tuple(sim.shape)} on "
            f"{sim.device}, strides {sim.stride()}; extension {status()})"
        )


def _outputs(rows: int) -> tuple[Tensor, Tensor, Tensor]:
    return (
        torch.empty(rows, dtype=torch.float32),
        torch.empty(rows, dtype=torch.int64),
        torch.empty(rows, dtype=torch.bool),
    )


def bf16_rows(sim: Tensor, k: int, ratio2: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per row of the bf16 block ``sim (n, hw)``: best value (float32), first best cell and
    ``count(sim > ratio2 * best) < k``."""
    if sim.dtype != torch.bfloat16:
        raise ValueError(f"bf16_rows reads a bfloat16 block, got {sim.dtype}")
    _check_block(sim)
    best, cell, passed = _outputs(len(sim))
    if len(sim):
        _rowpass.bf16_rows(
            sim.data_ptr(), len(sim), sim.shape[1], sim.stride(0), ratio2, k,
            best.data_ptr(), cell.data_ptr(), passed.data_ptr(), torch.get_num_threads(),
        )  # fmt: skip
    return best, cell, passed


def screen_rows(
    points: Tensor, sim: Tensor, cells: Tensor, bound, test, resolve: bool = False
) -> tuple[Tensor, ...]:
    """``matching.decide_rows`` of the screened block ``sim (n, hw)`` (bf16 or float32) with the
    float32 ``points (n, C)`` and ``cells (hw, C)``, a ``matching.ScreenBound`` and a
    ``matching.RatioTest``: best, cell, passed, undecided, each ``(n,)``.

    ``resolve``: the rows the bound leaves undecided are decided here, in float32 (best and cell
    then the row's float32 maximum): with the row's maximum ``m`` from the cells that can reach
    it, the cells with ``S' - e > ratio2 m`` are surely above the threshold, those with ``S' + e
    <= ratio2 m`` surely not, and only the band between them is computed, each cell's row read
    once for up to 128 waiting rows (about 2 % of the cells of a row at the factor 0.12, far
    fewer at 0.003, against all of them in ``matching.recompute``). Rows whose band memory cannot
    be allocated stay undecided."""
    _check_block(sim)
    n, hw = sim.shape
    channels = points.shape[-1] if points.ndim == 2 else -1
    _check("points", points, (n, channels), torch.float32)
    _check("cells", cells, (hw, channels), torch.float32)
    _check("bound.slack", bound.slack, (n,), torch.float32)
    _check("bound.exact_slack", bound.exact_slack, (n,), torch.float32)
    if (bound.row_residual is None) != (bound.cell_residual is None):
        raise ValueError("the bound needs both residuals (rows and cells) or neither")
    residuals = (0, 0)
    if bound.row_residual is not None:
        _check("bound.row_residual", bound.row_residual, (n,), torch.float32)
        _check("bound.cell_residual", bound.cell_residual, (hw,), torch.float32)
        residuals = (bound.row_residual.data_ptr(), bound.cell_residual.data_ptr())
    if test.k < 1:
        raise ValueError(f"the ratio test needs k >= 1, got {test.k}")
    best, cell, passed = _outputs(n)
    undecided = torch.empty_like(passed)
    if n:
        _rowpass.screen_rows(
            sim.data_ptr(), sim.dtype == torch.bfloat16, n, hw, sim.stride(0), test.ratio2,
            test.k, points.data_ptr(), points.stride(0), cells.data_ptr(), cells.stride(0),
            channels, bound.slack.data_ptr(), bound.exact_slack.data_ptr(), *residuals,
            int(resolve), best.data_ptr(), cell.data_ptr(), passed.data_ptr(), undecided.data_ptr(),
            torch.get_num_threads(),
        )  # fmt: skip
    return best, cell, passed, undecided
