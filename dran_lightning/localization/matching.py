"""Sparse-to-dense hypercolumn matching with the S2DHM ratio test, batched on device.

For every reference point (a hypercolumn sampled at a 3D point's reprojection in a keyframe) the
similarity to every cell of the query's stride-4 hypercolumn is one row of a matrix product. The
best cell is the match; it is kept when ``ratio**2 * best >= kth`` where ``kth`` is the k-th
highest similarity of the row, ``k = int(factor * h * w)`` (spec 4.2 step 6: ratio 0.9, factor
0.12 for Aachen/CMU, 0.006 for RobotCar and the original S2DHM).

The k-th value is never sorted for: ``kth <= thr`` holds exactly when fewer than ``k`` entries
of the row are strictly greater than ``thr``, so the test is one comparison and one count per
row, fused with the product chunk by chunk (memory bounded by ``max_chunk_bytes``).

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


@dataclass(frozen=True)
class SparseToDenseMatches:
    """Matches of reference points in a query (B batch entries, N points each).

    Attributes:
        p2d: ``(B, N, 2)`` float32 query pixel coordinates (x, y) at the resolution the
            hypercolumn was computed from (stride ``stride`` cells mapped to their pixel centres).
        score: ``(B, N)`` best similarity.
        valid: ``(B, N)`` bool, True where the point passed the ratio test (and the input mask).
        cell: ``(B, N)`` int64 flat index of the best cell (row-major over ``(h, w)``).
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


def _centred_operands(q: Tensor, ref: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Operands whose product is the centred cosine up to a positive factor per row.

    With ``m`` the mean query cell and unit cells ``q_j``: ``|q_j - m|^2 = 1 - 2 m.q_j + |m|^2``
    and ``(r - m).(q_j - m) = (r - m).q_j - (r - m).m``, so the product of the rows
    ``[r - m, -(r - m).m]`` with the columns ``[q_j; 1] / |q_j - m|`` is the centred product
    without centring the (C, hw) map: one scaling pass over it and one extra inner dimension.
    Rows are left unnormalised (argmax and ratio test are invariant to a positive row factor);
    the returned ``(B, N)`` norms ``|r - m|`` rescale the scores.

    Args:
        q: ``(B, C, hw)`` per-cell unit query hypercolumns; ref: ``(B, N, C)``.
    """
    B, C, hw = q.shape
    mean = q.mean(dim=-1)  # (B, C)
    dot = torch.bmm(mean.unsqueeze(1), q).squeeze(1)  # (B, hw)
    inv_norm = (1 - 2 * dot + (mean * mean).sum(-1, keepdim=True)).clamp_min(1e-12).rsqrt()
    q_aug = torch.empty(B, C + 1, hw, dtype=dtype, device=q.device)
    torch.mul(q, inv_norm.unsqueeze(1), out=q_aug[:, :C])
    q_aug[:, C] = inv_norm
    ref_c = ref - mean.unsqueeze(1)
    bias = (ref_c * mean.unsqueeze(1)).sum(-1, keepdim=True)
    ref_aug = torch.cat([ref_c, -bias], dim=-1).to(dtype)
    return q_aug, ref_aug, ref_c.norm(dim=-1).clamp_min(1e-12)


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
) -> SparseToDenseMatches:
    """Match reference descriptors against dense query hypercolumns.

    Args:
        ref_desc: ``(B, N, C)`` reference hypercolumn samples.
        query_hypercolumn: ``(B, C, h, w)`` query hypercolumns (L2-normalised per cell), or
            ``(C, h, w)`` shared by the whole batch.
        ref_mask: ``(B, N)`` bool, points to match (padding False); None = all.
        factor: ratio-test rank factor (``k = int(factor * h * w)``).
        ratio: ratio (squared in the test, as the reference).
        stride: stride of the hypercolumn in pixels.
        max_chunk_bytes: bound on the similarity block held at once.
        compute_dtype: dtype of the product (e.g. ``torch.bfloat16``); default the inputs'.
        center: subtract the query map's mean hypercolumn from both sides and re-normalise
            before the product (not in the reference; see the module docstring). Needs unit
            query cells (the network's hypercolumns are).

    Returns:
        :class:`SparseToDenseMatches`.
    """
    if ref_desc.ndim != 3:
        raise ValueError(f"ref_desc must be (B, N, C), got shape {tuple(ref_desc.shape)}")
    if query_hypercolumn.ndim == 3:
        query_hypercolumn = query_hypercolumn.unsqueeze(0).expand(len(ref_desc), -1, -1, -1)
    if query_hypercolumn.ndim != 4 or query_hypercolumn.shape[:2] != (
        ref_desc.shape[0],
        ref_desc.shape[2],
    ):
        raise ValueError(
            f"query_hypercolumn must be (B, C, h, w) with B, C = {tuple(ref_desc.shape[::2])} "
            f"of ref_desc, got {tuple(query_hypercolumn.shape)}"
        )
    B, N, C = ref_desc.shape
    h, w = query_hypercolumn.shape[-2:]
    k = ratio_test_k(h, w, factor)
    dtype = compute_dtype or ref_desc.dtype
    q, ref = query_hypercolumn.reshape(B, C, h * w), ref_desc
    row_scale = None
    if center:
        q, ref, row_scale = _centred_operands(q, ref, dtype)
    else:
        q, ref = q.to(dtype), ref.to(dtype)
    rows = max(1, max_chunk_bytes // (h * w * max(q.element_size(), 4)))
    scores, cells, passed = [], [], []
    for start in range(0, N, rows):
        sim = torch.bmm(ref[:, start : start + rows], q)  # (B, n, hw)
        best, cell = sim.max(dim=-1)
        above = (sim > (ratio**2) * best.unsqueeze(-1)).sum(dim=-1)
        scores.append(
            best.float() if row_scale is None else best.float() / row_scale[:, start : start + rows]
        )
        cells.append(cell)
        passed.append(above < k)
    score = torch.cat(scores, dim=1) if scores else ref_desc.new_zeros(B, 0)
    cell = torch.cat(cells, dim=1) if cells else ref_desc.new_zeros(B, 0, dtype=torch.long)
    valid = torch.cat(passed, dim=1) if passed else ref_desc.new_zeros(B, 0, dtype=torch.bool)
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
