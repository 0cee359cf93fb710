"""Global retrieval descriptor: GeM pooling, L2 normalisation and optional whitening.

GeM (docs/reference.md §2.4): per channel ``(mean_pixels clamp(x, 1e-6)^p)^(1/p)`` with a learned
scalar ``p``, then L2N ``x / (|x| + 1e-6)``. Whitening is an affine map ``W x + b`` followed by L2N
again (:func:`apply_whitening`, cirtorch's ``whitenapply``); it covers cirtorch's learned
``whiten.{weight,bias}``, its ``Lw`` (``P (x - m)``: ``W = P``, ``b = -P m``, docs/reference.md
§2.12, from a checkpoint's meta or a file such as ``sfm120k_whiten_ms.pth``: ``io.whitening_file``)
and PCA whitening learned on database descriptors (:func:`fit_pca_lw`, :func:`fit_pca_whitening`).
It is applied after multi-scale aggregation (the ``Lw`` convention).

Multi-scale descriptors (docs/reference.md §8.1) are ``DRANNet(image, scales=MULTISCALE)``: each
scale of (1, 1/sqrt 2, 1/2) through the encoder (the image bilinearly resized, align_corners=False,
after the input normalisation), GeM and L2N per scale, the mean of the three L2-normalised, then the
whitening.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

GEM_EPS = 1e-6
L2N_EPS = 1e-6


def l2n(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """cirtorch's L2N: x / (|x|_2 + 1e-6) along ``dim``."""
    return x / (x.norm(p=2, dim=dim, keepdim=True) + L2N_EPS)


class GeM(nn.Module):
    """Generalised-mean pooling with a learned exponent ``p`` (key ``p``, shape (1,))."""

    def __init__(self, p: float = 3.0):
        super().__init__()
        self.p = nn.Parameter(torch.full((1,), float(p)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W) -> (B, C)."""
        p = self.p.to(x.dtype)
        return x.clamp(min=GEM_EPS).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)


#: Exponent of :func:`regional_descriptor`'s GeM.
REGIONAL_GEM_P = 3.0


def regional_descriptor(hypercolumn: torch.Tensor, p: float = REGIONAL_GEM_P) -> torch.Tensor:
    """A place descriptor from the hypercolumn of the same forward pass: GeM (exponent ``p``) of
    each quarter of the map (the 2 x 2 grid, rows split at ``h // 2``, columns at ``w // 2``),
    each L2-normalised, concatenated (top-left, top-right, bottom-left, bottom-right) and halved
    to unit norm.

    The hypercolumn holds the encoder's mid-level layers as well as its deepest; the quarters keep
    where in the view things are. On a procedural city of 5,000 keyframes both rank the right
    place far above the frozen conv5 GeM (``GeM``, the reference's descriptor):
    ``docs/results.md``.

    Args:
        hypercolumn: ``(B, C, h, w)`` per-pixel L2-normalised, h, w >= 2.
    Returns:
        ``(B, 4 C)`` float32, unit norm.
    """
    if hypercolumn.ndim != 4 or min(hypercolumn.shape[-2:]) < 2:
        raise ValueError(
            f"hypercolumn must be (B, C, h, w) with h, w >= 2, got {tuple(hypercolumn.shape)}"
        )
    h, w = hypercolumn.shape[-2:]
    x = hypercolumn.float().clamp(min=GEM_EPS).pow(p)
    regions = [
        x[..., rows, cols].mean(dim=(-2, -1)).pow(1.0 / p)
        for rows in (slice(0, h // 2), slice(h // 2, h))
        for cols in (slice(0, w // 2), slice(w // 2, w))
    ]
    return torch.cat([l2n(r) for r in regions], dim=1) / 2.0


class RetrievalHead(nn.Module):
    """GeM + L2N (+ whitening + L2N). state_dict: ``pool.p`` (+ ``whiten.weight``, ``whiten.bias``).

    Args:
        whitening_dim: output dimension of the whitening (0 = no whitening); set by
            :meth:`set_whitening` when weights are loaded or fitted.
    """

    def __init__(self, dim: int, whitening_dim: int = 0):
        super().__init__()
        self.dim = dim
        self.pool = GeM()
        self.whiten: nn.Linear | None = None
        if whitening_dim:
            self.whiten = nn.Linear(dim, whitening_dim)

    @property
    def whitening_dim(self) -> int:
        return 0 if self.whiten is None else self.whiten.out_features

    @property
    def output_dim(self) -> int:
        return self.whitening_dim or self.dim

    def pool_normalize(self, fmap: torch.Tensor) -> torch.Tensor:
        """fmap: (B, C, H, W) relu5_3 -> (B, C) L2-normalised GeM descriptor, float32."""
        return l2n(self.pool(fmap.float()))

    def whiten_normalize(self, descriptor: torch.Tensor) -> torch.Tensor:
        """descriptor: (B, C) -> (B, whitening_dim) whitened, L2-normalised (identity if none)."""
        if self.whiten is None:
            return descriptor
        return apply_whitening(descriptor, self.whiten.weight, self.whiten.bias)

    def set_whitening(self, weight: torch.Tensor | None, bias: torch.Tensor | None = None) -> None:
        """Install ``W x + b`` (weight (D_out, C), bias (D_out,)), or remove it with None."""
        if weight is None:
            self.whiten = None
            return
        if weight.ndim != 2 or weight.shape[1] != self.dim:
            raise ValueError(
                f"whitening weight must have shape (D_out, {self.dim}), got {tuple(weight.shape)}"
            )
        bias = torch.zeros(weight.shape[0]) if bias is None else bias.reshape(-1)
        if bias.shape[0] != weight.shape[0]:
            raise ValueError(
                f"whitening bias must have shape ({weight.shape[0]},), got {tuple(bias.shape)}"
            )
        device = self.pool.p.device
        linear = nn.Linear(self.dim, weight.shape[0], device=device)
        with torch.no_grad():
            linear.weight.copy_(weight)
            linear.bias.copy_(bias)
        self.whiten = linear


def apply_whitening(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """cirtorch's ``whitenapply``: ``l2n(W x + b)``; x (..., D), weight (D_out, D), bias (D_out,)
    -> (..., D_out) in the dtype of ``x``."""
    return l2n(F.linear(x, weight.to(x.dtype), bias.to(x.dtype)))


def whitening_from_lw(m: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cirtorch ``Lw`` m (D, 1), P (D_out, D): ``P (x - m)`` as weight (D_out, D), bias (D_out,)."""
    m = torch.as_tensor(m, dtype=torch.float64).reshape(-1)
    P = torch.as_tensor(P, dtype=torch.float64)
    if P.ndim != 2 or P.shape[1] != m.shape[0]:
        raise ValueError(f"Lw P must be (D_out, {m.shape[0]}) for m of {m.shape[0]}, got {P.shape}")
    return P.float(), (-(P @ m)).float()


def fit_pca_lw(
    descriptors: torch.Tensor, dim: int | None = None, shrinkage: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """PCA whitening learned on database descriptors (cirtorch ``pcawhitenlearn``), as an ``Lw``.

    ``m`` is the mean and ``P = diag(lambda + s)^(-1/2) E^T`` on the top ``dim`` eigenpairs of the
    covariance ``(Xc Xc^T + (Xc Xc^T)^T) / 2N``, sorted by descending eigenvalue. With
    ``dim = D`` and ``shrinkage = 0`` this is the reference's whitening (docs/reference.md §8.1),
    computed with ``eigh`` in float64 instead of ``eig`` (which can return complex values; the
    eigenvectors agree up to sign, which changes no dot product of whitened descriptors). The
    reference keeps all dimensions, which is singular when there are fewer images than dimensions
    (docs/reference.md §10.5): ``dim`` defaults to ``min(D, N - 1)`` (the rank of the centred data),
    ``shrinkage`` adds ``shrinkage * mean(lambda)`` to every eigenvalue, and eigenvalues are floored
    at float64 precision relative to the largest.

    Args:
        descriptors: (N, D) database descriptors, N >= 2 (unwhitened: remove an installed
            whitening first).
        dim: number of output dimensions, 1 <= dim <= D.
        shrinkage: non-negative eigenvalue regulariser, relative to the mean eigenvalue.
    Returns:
        m (D, 1) and P (dim, D), float64 (the layout of cirtorch's ``Lw``).
    """
    if descriptors.ndim != 2 or descriptors.shape[0] < 2:
        raise ValueError(
            f"descriptors must be (N, D) with N >= 2, got shape {tuple(descriptors.shape)}"
        )
    if shrinkage < 0:
        raise ValueError(f"shrinkage must be >= 0, got {shrinkage}")
    n, d = descriptors.shape
    dim = min(d, n - 1) if dim is None else dim
    if not 1 <= dim <= d:
        raise ValueError(f"dim must be in [1, {d}], got {dim}")
    x = descriptors.detach().to(torch.float64)
    mean = x.mean(dim=0)
    centred = x - mean
    cov = centred.T @ centred / n
    eigvals, eigvecs = torch.linalg.eigh((cov + cov.T) / 2)
    eigvals, eigvecs = eigvals.flip(0)[:dim], eigvecs.flip(1)[:, :dim]
    eigvals = eigvals.clamp_min(0) + shrinkage * eigvals.clamp_min(0).mean()
    floor = torch.finfo(torch.float64).eps * max(float(eigvals[0]), 1e-300)
    P = eigvecs.T / eigvals.clamp_min(floor).sqrt()[:, None]
    return mean[:, None], P


def fit_pca_whitening(
    descriptors: torch.Tensor, dim: int | None = None, shrinkage: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fit_pca_lw` as weight (dim, D) and bias (dim,), float32, ready to install with
    ``net.embedding.set_whitening(weight, bias)`` or to use with :func:`apply_whitening`."""
    return whitening_from_lw(*fit_pca_lw(descriptors, dim, shrinkage))
