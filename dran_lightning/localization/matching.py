"""Sparse-to-dense hypercolumn matching with the S2DHM ratio test, batched on device.

For every reference point (a hypercolumn sampled at a 3D point's reprojection in a keyframe) the
similarity to every cell of the query's stride-4 hypercolumn is one row of a matrix product. The
best cell is the match; it is kept when ``ratio**2 * best >= kth`` where ``kth`` is the k-th
highest similarity of the row, ``k = int(factor * h * w)`` (spec 4.2 step 6: ratio 0.9, factor
0.12 for Aachen/CMU, 0.006 for RobotCar and the original S2DHM).

The k-th value is never sorted for: ``kth <= thr`` holds exactly when fewer than ``k`` entries
of the row are strictly greater than ``thr``, so the test is one comparison and one count per
row, fused with the product chunk by chunk (memory bounded by ``max_chunk_bytes``).

Screening (option ``screen``): the product is the cost (at 1024x768, 5 candidates of ~3800
points: 3.9 TFLOP in float32). A bfloat16 product runs about 5x faster on CPUs with bf16 matrix
units, and a rigorous bound on its error (:func:`screen_error_bound`) tells, per row, whether
the float32 ratio test surely passes, surely fails, or cannot be decided from it; undecided rows
(a few percent) are recomputed in float32, and the best cell of a passing row is picked in
float32 among the cells the bound cannot rule out (the torch passes look for them in the row's
top 32 in bf16 and scan the whole row only when more cells can reach the float32 value at the
bf16 peak; the compiled passes scan every row as they count). The decisions are those of the
float32 product (up to float32 rounding, like any other summation order). At 1024x768 this
takes about 3 s where the float32 product takes 16 s.

Memory and speed on the CPU: every product goes into a preallocated block (fresh pages for each
block cost as much as a bf16 product); the query cells are read as rows of a channels-last
hypercolumn (`models.hypercolumn`), which the product takes transposed for free. The passes over
a bf16 block (maximum, counts, the screen's candidates) are compiled C where a C compiler exists
(:mod:`.native`: row by row in the cache, about 3x faster); otherwise they run in torch, on float32
copies of cache-sized slices (comparisons and sums of bf16 are several times slower), with the
same decisions.

Centering (option, off in the reference): post-ReLU hypercolumns share a large positive mean, so
the cosine similarity of a point to most cells is close to its best one and the ratio test rejects
nearly everything for networks whose features are not sparse. Subtracting the query map's mean
hypercolumn from both sides (then re-normalising) removes that common component; it changes
neither the cost nor, for a zero-mean map, the result.

Pixel convention: cell ``a`` of a stride-``s`` map covers pixels ``s*a .. s*a + s - 1``; its
centre is ``s*a + (s - 1)/2`` = ``4a + 1.5`` for stride 4 (the reference uses ``4a + 2``, 0.5 px
off under the pixel-centre-at-integer convention, spec 10.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import native


@dataclass(frozen=True)
class SparseToDenseMatches:
    """Matches of reference points in a query (B batch entries, N points each).

    Attributes:
        p2d: ``(B, N, 2)`` float32 query pixel coordinates (x, y) at the resolution the
            hypercolumn was computed from (stride ``stride`` cells mapped to their pixel centres).
        score: ``(B, N)`` best similarity.
        valid: ``(B, N)`` bool, True where the point passed the ratio test (and the input mask).
        cell: ``(B, N)`` int64 flat index of the best cell (row-major over ``(h, w)``).

    With screening, ``cell`` and ``score`` of points that fail the ratio test come from the
    bfloat16 product (the best cell there, its score within the error bound).
    """

    p2d: Tensor
    score: Tensor
    valid: Tensor
    cell: Tensor


def ratio_test_k(h: int, w: int, factor: float) -> int:
    """The rank ``k = int(factor * h * w)`` of the ratio test, at least 1."""
    if not 0 < factor <= 1:
        raise ValueError(f"ratio-test factor must be in (0, 1], got {factor}")
    return max(1, int(factor * h * w))


#: Float32 scratch of the passes over a reduced-precision product: rows of the (larger) bf16
#: product block are screened or counted this many bytes at a time, so that they stay in cache
#: (fastest of 1, 4, 6, 8, 12, 16 and 32 MB on a 2-core Xeon with 2 MB of L2 per core).
PASS_BLOCK_BYTES = 8 * 2**20


def _pass_rows(width: int) -> int:
    """Rows of ``width`` float32 values in one ``PASS_BLOCK_BYTES`` slice (at least one)."""
    return max(1, PASS_BLOCK_BYTES // (width * 4))


#: Entries per row of the screened product kept as candidates for its maximum (rows with more
#: candidates fall back to a scan of the whole row).
SCREEN_TOP_K = 32

#: Unit roundoff of bfloat16 (8 significant bits, round to nearest).
_BF16_U = 2.0**-8


def screen_error_bound(num_channels: int) -> float:
    """Bound ``g`` with ``|bf16 product - exact product| <= g * |row| * |column|``.

    Rounding both operands to bfloat16 changes each term ``a_i b_i`` by at most ``(2u + u^2)
    |a_i b_i|``; the float32 accumulation of ``K`` exact bf16 products adds at most ``K 2^-24
    sum|a_i b_i|`` and rounding the result to bfloat16 another ``u`` of it. With
    ``sum|a_i b_i| <= |a||b|`` (Cauchy-Schwarz) the total is below ``(3u + 2u^2 + K 2^-24)
    |a||b|``; the returned value rounds ``3u`` up to ``3.1u`` for the float32 arithmetic that
    evaluates the bound itself, including the norms (within a relative ``K 2^-24``).
    """
    return 3.1 * _BF16_U + 2 * _BF16_U**2 + num_channels * 2.0**-24


def _exact_rows(
    r: Tensor, q: Tensor, k: int, ratio2: float, out: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Best value, best cell and ratio-test outcome of rows ``r`` against ``q`` (one product
    into the preallocated ``out`` of at least ``(n, hw)``: no fresh pages per block)."""
    sim = torch.mm(r, q, out=out[: len(r)])
    if sim.dtype == torch.float32:  # strictly above ratio^2 * best, counted in place
        best, cell = sim.max(dim=-1)
        return best, cell, sim.gt_(ratio2 * best.unsqueeze(-1)).sum(dim=-1) < k
    if native.usable(sim):  # the compiled passes, row by row in the cache
        return native.bf16_rows(sim, k, ratio2)
    # reduced precision: comparisons and sums of bf16 are slow on the CPU, so the maximum and
    # the count run on float32 copies of cache-sized slices (exact: bf16 values are float32s)
    step = _pass_rows(sim.shape[1])
    scratch = sim.new_empty((min(len(sim), step), sim.shape[1]), dtype=torch.float32)
    parts = []
    for i in range(0, len(sim), step):
        block = scratch[: len(sim) - i].copy_(sim[i : i + step])
        best, cell = block.max(dim=-1)
        parts.append((best, cell, block.gt_(ratio2 * best.unsqueeze(-1)).sum(dim=-1) < k))
    best, cell, passed = (torch.cat(x) for x in zip(*parts))
    return best, cell, passed


def _count_above(sim: Tensor, threshold: Tensor, buffer: Tensor) -> Tensor:
    """Per-row count of ``sim > threshold`` through a float32 scratch ``buffer`` (fast path)."""
    buffer = buffer[: len(sim)]
    buffer.copy_(sim)
    return buffer.gt_(threshold.unsqueeze(-1)).sum(dim=-1)


def _bf16_product(a: Tensor, b: Tensor, out: Tensor) -> Tensor:
    """``a @ b`` into ``out``, accumulated in float32 as :func:`screen_error_bound` assumes
    (cuBLAS may otherwise reduce split-K partial sums in bfloat16)."""
    if not a.is_cuda:
        return torch.mm(a, b, out=out)
    flags = torch.backends.cuda.matmul
    reduced = flags.allow_bf16_reduced_precision_reduction
    flags.allow_bf16_reduced_precision_reduction = False
    try:
        return torch.mm(a, b, out=out)
    finally:
        flags.allow_bf16_reduced_precision_reduction = reduced


def _screened_rows(
    r: Tensor, sim: Tensor, q_t: Tensor, err: Tensor, k: int, ratio2: float, buffer: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_exact_rows` decided from a bfloat16 product, except where it cannot decide.

    With ``e`` the bound of :func:`screen_error_bound` on each entry of the bf16 product ``S'``
    (``sim``, computed by the caller in blocks larger than these rows: an efficient product),
    ``m'`` its row maximum and ``v`` the float32 value of the cell where ``S'`` peaks, the exact
    maximum ``m`` lies in ``[max(v, m' - e), m' + e]``. An entry is surely above the exact
    threshold ``ratio^2 m`` when ``S' > ratio^2 (m' + e) + e`` and surely not when ``S' <=
    ratio^2 max(v, m' - e) - e``. The two counts bound the exact count: a row passes when even
    the upper count is below ``k``, fails when the lower count reaches ``k``, and is undecided
    otherwise (the caller recomputes it in float32, in one product with the other undecided
    rows). The best cell of a passing row is the best, in float32, of the entries with ``S' >=
    v - e``: only they can reach ``v`` (ties included, which go to the first cell).

    Args:
        r: ``(n, C)`` float32 rows; sim: ``(n, hw)`` their bf16 product with the query cells
            ``q_t``: ``(hw, C)`` float32; err: ``(n,)`` the bound ``e`` of each row; buffer:
            float32 scratch of at least ``(n, hw)``.
    """
    # the SCREEN_TOP_K largest entries: the peak, and usually every cell that can reach it
    top_values, top_cells = sim.topk(min(SCREEN_TOP_K, sim.shape[1]), dim=-1, sorted=False)
    best = top_values.amax(dim=-1, keepdim=True)
    cell = torch.where(top_values == best, top_cells, sim.shape[1]).amin(dim=-1)  # first peak
    best = best.squeeze(-1).float()
    at_peak = (r * q_t[cell]).sum(dim=-1)
    low, high = torch.maximum(at_peak, best - err), best + err
    passed = _count_above(sim, ratio2 * low - err, buffer) < k
    undecided = ~passed
    if undecided.any():  # rows that may fail: do they surely fail?
        rows = undecided.nonzero().squeeze(1)
        lower = _count_above(sim[rows], ratio2 * high[rows] + err[rows], buffer)
        undecided[rows[lower >= k]] = False
    if passed.any():  # entries that can reach the value at the peak of a passing row, in float32
        floor = (at_peak - err).unsqueeze(-1)
        # a row whose k-th largest entry is below the floor has all its candidates in the top k
        complete = top_values.float().min(dim=-1).values < floor.squeeze(-1)
        which, slot = (
            (passed & complete)
            .unsqueeze(-1)
            .logical_and(top_values >= floor)
            .nonzero(as_tuple=True)
        )
        cols = top_cells[which, slot]
        rest = (passed & ~complete).nonzero().squeeze(1)
        if len(rest):  # the others: every entry of the row above the floor
            near = buffer[: len(rest)]
            near.copy_(sim[rest]).sub_(floor[rest])
            rest_which, rest_cols = near.ge_(0).nonzero(as_tuple=True)
            which, cols = torch.cat([which, rest[rest_which]]), torch.cat([cols, rest_cols])
        values = (r[which] * q_t[cols]).sum(dim=-1)
        top = values.new_full((len(r),), -torch.inf).scatter_reduce(0, which, values, "amax")
        at_top = values == top[which]
        first = torch.full_like(cell, len(q_t)).scatter_reduce(
            0, which[at_top], cols[at_top], "amin"
        )
        best, cell = torch.where(passed, top, best), torch.where(passed, first, cell)
    return best, cell, passed, undecided


def _as_rows(x: Tensor, mean: Tensor | None, dtypes: tuple[torch.dtype, ...]) -> list[Tensor]:
    """Rows ``x`` ``(n, C)`` in each of ``dtypes``: with ``mean``, centred and re-normalised (then
    contiguous), one cache-sized float32 slice at a time, written straight into each output (no
    full-size float32 temporaries: fresh pages and memory passes cost as much as the work)."""
    if mean is None:
        return [x.to(dtype) for dtype in dtypes]
    outputs = [x.new_empty(x.shape, dtype=dtype) for dtype in dtypes]
    step = _pass_rows(x.shape[1])
    scratch = x.new_empty((min(step, len(x)), x.shape[1]), dtype=torch.float32)
    for i in range(0, len(x), step):
        part = torch.sub(x[i : i + step], mean, out=scratch[: len(x) - i])
        part.div_(part.norm(dim=1, keepdim=True).clamp_min(1e-12))
        for out in outputs:
            out[i : i + step].copy_(part)
    return outputs


def match_sparse_to_dense(
    ref_desc: Tensor,
    query_hypercolumn: Tensor,
    ref_mask: Tensor | None = None,
    factor: float = 0.12,
    ratio: float = 0.9,
    stride: int = 4,
    max_chunk_bytes: int = 256 * 2**20,
    compute_dtype: torch.dtype | None = None,
    center: bool = False,
    screen: bool = False,
) -> SparseToDenseMatches:
    """Match reference descriptors against dense query hypercolumns.

    Args:
        ref_desc: ``(B, N, C)`` reference hypercolumn samples.
        query_hypercolumn: ``(B, C, h, w)`` query hypercolumns (L2-normalised per cell), or
            ``(C, h, w)`` shared by the whole batch (then all B x N rows form one product).
        ref_mask: ``(B, N)`` bool, points to match (padding False); None = all.
        factor: ratio-test rank factor (``k = int(factor * h * w)``).
        ratio: ratio (squared in the test, as the reference).
        stride: stride of the hypercolumn in pixels.
        max_chunk_bytes: bound on the similarity block held at once.
        compute_dtype: dtype of the product (e.g. ``torch.bfloat16``); default the inputs'.
            Ignored when screening.
        center: subtract the query map's mean hypercolumn from both sides and re-normalise
            before the product (not in the reference; see the module docstring).
        screen: decide from a bfloat16 product and recompute in float32 only what it cannot
            decide (see :func:`_screened_rows`): the float32 decisions, about 3x faster where
            bf16 matrix units exist.

    Returns:
        :class:`SparseToDenseMatches`.
    """
    if ref_desc.ndim != 3:
        raise ValueError(f"ref_desc must be (B, N, C), got shape {tuple(ref_desc.shape)}")
    B, N, C = ref_desc.shape
    shared = query_hypercolumn.ndim == 3
    if shared:
        query_hypercolumn = query_hypercolumn.unsqueeze(0)
    if query_hypercolumn.ndim != 4 or query_hypercolumn.shape[:2] != (
        1 if shared else B,
        C,
    ):
        raise ValueError(
            f"query_hypercolumn must be (B, C, h, w) with B, C = {(B, C)} "
            f"of ref_desc, got {tuple(query_hypercolumn.shape)}"
        )
    h, w = query_hypercolumn.shape[-2:]
    k, ratio2 = ratio_test_k(h, w, factor), ratio**2
    refs = ref_desc.reshape(1, B * N, C) if shared else ref_desc
    dtype = torch.float32 if screen else compute_dtype or ref_desc.dtype
    # product blocks of max_chunk_bytes (large: an efficient product); the screen's passes go
    # PASS_BLOCK_BYTES of float32 at a time, its undecided rows in float32 blocks
    rows = max(1, max_chunk_bytes // (h * w * (2 if screen else dtype.itemsize)))
    sub = _pass_rows(h * w)
    exact_rows = max(1, max_chunk_bytes // (h * w * 4))
    scores, cells, passed = [], [], []
    for qmap, ref in zip(query_hypercolumn, refs if N else []):
        # the cells as rows (h*w, C): a view, contiguous for a channels-last map
        q_rows = qmap.permute(1, 2, 0).flatten(0, 1)
        mean = q_rows.mean(dim=0) if center else None
        if screen:  # float32 cells as rows (the gathers of _screened_rows), bf16 as columns
            both = (torch.float32, torch.bfloat16)
            q_rows, q_bf16 = (t.contiguous() for t in _as_rows(q_rows, mean, both))
            ref, ref_bf16 = (t.contiguous() for t in _as_rows(ref, mean, both))
            # centred cells were just normalised: norm 1 up to rounding (within the bound's slack)
            q_norm = 1.0 if center else float(q_rows.norm(dim=1).max())
            q_bf16, qmap = q_bf16.T, q_rows
            out = q_bf16.new_empty(min(rows, len(ref)), h * w)
            compiled = native.usable(out)  # else the torch passes, through a float32 scratch
            buffer = None if compiled else qmap.new_empty(min(sub, len(ref)), h * w)
            outputs = []
            for i in range(0, len(ref), rows):
                block = ref[i : i + rows]
                sim = _bf16_product(ref_bf16[i : i + rows], q_bf16, out[: len(block)])
                err = screen_error_bound(C) * block.norm(dim=-1) * q_norm
                if compiled:
                    outputs.append(native.screen_rows(block, sim, qmap, err, k, ratio2))
                    continue
                outputs += [
                    _screened_rows(block[s], sim[s], qmap, err[s], k, ratio2, buffer)
                    for s in (slice(j, j + sub) for j in range(0, len(block), sub))
                ]
            del out, buffer, sim
        else:
            (q_rows,), (ref,) = _as_rows(q_rows, mean, (dtype,)), _as_rows(ref, mean, (dtype,))
            qmap = q_rows.T  # (C, h*w)
            out = qmap.new_empty(min(rows, len(ref)), h * w)
            outputs = [
                _exact_rows(ref[i : i + rows], qmap, k, ratio2, out)
                for i in range(0, len(ref), rows)
            ]
        best, cell, ok = (torch.cat(part) for part in list(zip(*outputs))[:3])
        if screen:  # the undecided rows, in float32, in blocks as large as the exact path's
            undecided = torch.cat([output[3] for output in outputs]).nonzero().squeeze(1)
            out = qmap.new_empty(min(exact_rows, len(undecided)), h * w)
            for i in range(0, len(undecided), exact_rows):
                index = undecided[i : i + exact_rows]
                best[index], cell[index], ok[index] = _exact_rows(
                    ref[index], qmap.T, k, ratio2, out
                )
        scores.append(best), cells.append(cell), passed.append(ok)
    score = torch.cat(scores).reshape(B, N) if scores else ref_desc.new_zeros(B, N)
    cell = torch.cat(cells).reshape(B, N) if cells else ref_desc.new_zeros(B, N, dtype=torch.long)
    valid = torch.cat(passed).reshape(B, N) if passed else ref_desc.new_zeros(B, N).bool()
    if ref_mask is not None:
        valid = valid & ref_mask
    offset = (stride - 1) / 2.0
    p2d = torch.stack([cell % w, torch.div(cell, w, rounding_mode="floor")], dim=-1).float()
    return SparseToDenseMatches(p2d=p2d * stride + offset, score=score, valid=valid, cell=cell)


def best_per_cell(cell: Tensor, score: Tensor) -> Tensor:
    """Keep, among matches that share a query cell, only the best-scoring one.

    Without it many points of a poorly textured region match the same few cells, and RANSAC
    prefers a degenerate pose that projects them all there (a camera far away, every point on
    one pixel) over the true one. Ties go to the earlier match.

    Args:
        cell: ``(M,)`` flat cell indices; score: ``(M,)``.

    Returns:
        ``(M,)`` bool mask of the kept matches.
    """
    keep = torch.zeros(len(cell), dtype=torch.bool, device=cell.device)
    if len(cell) == 0:
        return keep
    order = torch.sort(score, descending=True, stable=True).indices
    _, inverse = torch.unique(cell[order], return_inverse=True)
    rank = torch.arange(len(order), device=cell.device)
    first = torch.full((int(inverse.max()) + 1,), len(order), device=cell.device)
    first = first.scatter_reduce(0, inverse, rank, reduce="amin")
    keep[order[first]] = True
    return keep
