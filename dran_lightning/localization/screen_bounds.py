"""The bounds of matching's screens: float32 and bfloat16 rounding, and the principal subspace.

A screen (``matching.decide_rows``) takes the float32 decisions of the ratio test from a cheaper
product ``S'`` and a rigorous bound of ``|S' - S|`` per entry (:class:`ScreenBound`): the rounding
of a bf16 product (:func:`screen_error_bound`), or the residuals of both operands outside a
principal subspace of the rows (:func:`principal_basis`, :func:`subspace_operands`), plus the
rounding of every float32 step (:func:`float32_error_bound`). Shapes: ``points (n, C)``, ``cells
(hw, C)``, ``basis (C, d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor


@dataclass(frozen=True)
class ScreenBound:
    """Bound of a screened product ``S' (n, hw)`` against any float32 evaluation of ``S``.

    ``|S'_ij - S_ij| <= row_residual_i * cell_residual_j + slack_i`` (the product term only for
    the subspace screen), and two float32 evaluations of one ``S_ij`` differ by at most
    ``exact_slack_i``.

    Attributes:
        slack, exact_slack: ``(n,)`` float32.
        row_residual: ``(n,)`` float32 or None; cell_residual: ``(hw,)`` float32 or None.
    """

    slack: Tensor
    exact_slack: Tensor
    row_residual: Tensor | None = None
    cell_residual: Tensor | None = None

    def rows(self, index: slice) -> ScreenBound:
        """The bound of the rows ``index``."""
        residual = None if self.row_residual is None else self.row_residual[index]
        return replace(
            self,
            slack=self.slack[index],
            exact_slack=self.exact_slack[index],
            row_residual=residual,
        )


#: Unit roundoff of bfloat16 (8 significant bits, round to nearest) and of float32.
_BF16_U = 2.0**-8
_F32_U = 2.0**-24


def screen_error_bound(num_channels: int) -> float:
    """Bound ``g`` with ``|bf16 product - exact product| <= g * |row| * |column|``.

    Rounding both operands to bfloat16 changes each term ``a_i b_i`` by at most ``(2u + u^2)
    |a_i b_i|``; the float32 accumulation of ``K`` exact bf16 products adds at most ``K 2^-24
    sum|a_i b_i|`` and rounding the result to bfloat16 another ``u`` of it. With
    ``sum|a_i b_i| <= |a||b|`` (Cauchy-Schwarz) the total is below ``(3u + 2u^2 + K 2^-24)
    |a||b|``; the returned value rounds ``3u`` up to ``3.1u`` for the float32 arithmetic that
    evaluates the bound itself, including the norms (within a relative ``K 2^-24``).
    """
    return 3.1 * _BF16_U + 2 * _BF16_U**2 + num_channels * _F32_U


def float32_error_bound(num_channels: int) -> float:
    """Bound ``|float32 dot product - exact| <= g * |a| * |b|`` for ``K`` channels: ``K u``
    (recursive summation, first order, Cauchy-Schwarz), 5 % added for the second order."""
    return 1.05 * num_channels * _F32_U


def norms(x: Tensor) -> Tensor:
    """Euclidean norms of the rows of ``x (..., C)``."""
    return torch.linalg.vector_norm(x, dim=-1)


#: Rows of the cells and of the points (each) the principal directions are estimated from.
BASIS_SAMPLES = 1024
#: The subspace dimension grows in steps of ``SUBSPACE_STEP`` up to ``C / 4`` (and at most
#: ``SUBSPACE_MAX``) until it captures ``SUBSPACE_ENERGY`` of the sample's energy; where even the
#: largest captures less than ``SUBSPACE_MIN_ENERGY`` the screen would leave too many rows
#: undecided, and the exact path runs instead.
SUBSPACE_STEP = 32
SUBSPACE_MAX = 256
SUBSPACE_ENERGY = 0.93
SUBSPACE_MIN_ENERGY = 0.8
POWER_ITERATIONS = 2


def _evenly(x: Tensor, count: int) -> Tensor:
    """At most ``count`` rows of ``x``, evenly spaced."""
    if len(x) <= count:
        return x
    return x[torch.linspace(0, len(x) - 1, count, device=x.device).long()]


def _orthonormal(y: Tensor) -> Tensor:
    """An orthonormal basis ``(C, m')`` of the columns of ``y (C, m)``, ``m' <= m``: two rounds of
    Gram-matrix orthogonalisation (``y V L^-1/2`` from ``eigh(y^T y)``) in float64, dropping the
    directions of negligible energy (far cheaper than a QR factorisation on the CPU)."""
    basis = y.double()
    for _ in range(2):
        energy, vectors = torch.linalg.eigh(basis.T @ basis)
        keep = energy > 1e-12 * energy[-1]
        basis = basis @ (vectors[:, keep] / energy[keep].sqrt())
    return basis.float()


def principal_basis(cells: Tensor, points: Tensor) -> Tensor | None:
    """Orthonormal leading principal directions ``(C, d)`` of the rows of ``cells (hw, C)`` and
    ``points (n, C)`` (second moments of evenly spaced samples of each, normalised:
    ``POWER_ITERATIONS`` of subspace iteration from a fixed random start, then Rayleigh-Ritz),
    ``d`` chosen by the ``SUBSPACE_*`` constants; None where no ``d <= C / 4`` captures
    ``SUBSPACE_MIN_ENERGY``."""
    channels = cells.shape[1]
    max_dim = min(SUBSPACE_MAX, channels // 4) // SUBSPACE_STEP * SUBSPACE_STEP
    if max_dim < SUBSPACE_STEP:
        return None
    # directions only: a row's margins in the ratio test scale with its norm, as its residual
    sample = torch.cat([_evenly(cells, BASIS_SAMPLES), _evenly(points, BASIS_SAMPLES)])
    sample = sample / norms(sample).clamp_min(1e-12).unsqueeze(-1)
    basis = torch.randn(channels, max_dim, generator=torch.Generator().manual_seed(0))
    basis = basis.to(sample.device)
    for _ in range(POWER_ITERATIONS):
        basis = _orthonormal(sample.T @ (sample @ basis))
    projected = sample @ basis
    energy, directions = torch.linalg.eigh(projected.T @ projected)  # ascending
    captured = (energy.flip(0).cumsum(0) / torch.linalg.vector_norm(sample).square()).tolist()
    if len(captured) < max_dim or captured[-1] < SUBSPACE_MIN_ENERGY:
        return None
    dims = range(SUBSPACE_STEP, max_dim + 1, SUBSPACE_STEP)
    dim = next(d for d in dims if d == max_dim or captured[d - 1] >= SUBSPACE_ENERGY)
    return basis @ directions.flip(1)[:, :dim].float()


def _residualnorms(x_norms: Tensor, projected: Tensor, slack: float) -> Tensor:
    """Upper bounds of ``|x - P x_p|`` from ``|x|`` and ``x_p = P^T x`` (``subspace_operands``)."""
    square = x_norms.square()
    return (square - norms(projected).square()).clamp_min_(0).add_(slack * square).sqrt_()


def subspace_operands(
    points: Tensor, cells: Tensor, basis: Tensor, product_dtype: torch.dtype = torch.float32
) -> tuple[ScreenBound, Tensor, Tensor]:
    """The bound and the reduced operands ``(n, d)``, ``(hw, d)`` of the product of ``points (n,
    C)`` and ``cells (hw, C)`` in the subspace of the orthonormal ``basis (C, d)``.

    With ``x_p = P^T x`` (computed in float32) for the points and the cells, ``r.q = r_p.q_p +
    r_perp.q_perp`` up to terms of the order of float32 rounding (those of ``P^T P - I``,
    measured, and of computing ``x_p``), ``|r_perp.q_perp| <= |r_perp| |q_perp|``
    (Cauchy-Schwarz) and ``|x_perp|^2 = |x|^2 - |x_p|^2``. The bound of an entry is the product
    of the residual norms plus a slack per row for the rounding: of the plain float32 product
    (:func:`float32_error_bound` of ``C``), of the reduced product (of ``d``, or
    :func:`screen_error_bound` when ``product_dtype`` is bfloat16), of ``x_p`` (``sqrt(d)``
    times that of ``C``, twice) and of ``P^T P - I`` (three times its norm).
    """
    channels, dim = basis.shape
    eye = torch.eye(dim, device=basis.device)
    orthogonality = float(torch.linalg.matrix_norm(basis.T @ basis - eye))
    gamma = float32_error_bound(channels)
    projection = 2 * math.sqrt(dim) * gamma + 3 * orthogonality
    point_proj, cell_proj = points @ basis, cells @ basis
    point_norms, cell_norms = norms(points), norms(cells)
    residual_slack = projection + gamma + float32_error_bound(dim) + 4 * _F32_U
    cell_norm = float(cell_norms.max())
    product = float32_error_bound(dim)
    if product_dtype == torch.bfloat16:
        product = screen_error_bound(dim) * float(norms(cell_proj).max()) / cell_norm
    bound = ScreenBound(
        slack=(gamma + product + projection) * point_norms * cell_norm,
        exact_slack=2 * gamma * point_norms * cell_norm,
        row_residual=_residualnorms(point_norms, point_proj, residual_slack),
        cell_residual=_residualnorms(cell_norms, cell_proj, residual_slack),
    )
    return bound, point_proj.to(product_dtype), cell_proj.to(product_dtype)
