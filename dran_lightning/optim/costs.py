"""Robust costs and damping for the feature-metric Levenberg-Marquardt solver."""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["FixedDamping", "LearnedDamping", "scaled_cauchy"]


def scaled_cauchy(cost: torch.Tensor, scale: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled Barron loss with alpha = 0 (Cauchy / Lorentzian) on squared residuals.

    ``rho(e) = 2 c^2 log(1 + e / (2 c^2))`` and ``rho'(e) = 1 / (1 + e / (2 c^2))``.

    Args:
        cost: squared residual norms ``e >= 0``, any shape.
        scale: ``c``.

    Returns:
        ``(rho(e), rho'(e))``, both of the shape of ``cost``.
    """
    two_c2 = 2 * scale**2
    ratio = cost / two_c2
    return two_c2 * torch.log1p(ratio), 1 / (1 + ratio)


class LearnedDamping(nn.Module):
    """Per-DoF damping ``lambda = 10^(min + sigmoid(const) (max - min))``, learned.

    The parameter is ``const`` (6,), zeros at init (``lambda = 10^-0.5`` with the default range),
    DoF order (tx, ty, tz, wx, wy, wz): the reference's ``dampingnet.const``.
    """

    def __init__(self, log_range: tuple[float, float] = (-6.0, 5.0), num_params: int = 6):
        super().__init__()
        if not log_range[0] < log_range[1]:
            raise ValueError(f"log_range must be (min, max) with min < max; got {log_range}")
        self.log_range = tuple(float(v) for v in log_range)
        self.const = nn.Parameter(torch.zeros(num_params))

    def forward(self) -> torch.Tensor:
        """Damping factors, (6,)."""
        low, high = self.log_range
        return 10.0 ** (low + self.const.sigmoid() * (high - low))


class FixedDamping(nn.Module):
    """Constant damping ``lambda`` for every DoF (nothing learned, nothing in the state dict)."""

    def __init__(self, lambda_: float = 1e-2, num_params: int = 6):
        super().__init__()
        if not (lambda_ >= 0 and math.isfinite(lambda_)):
            raise ValueError(f"damping lambda must be finite and >= 0; got {lambda_}")
        self.register_buffer("lambda_", torch.full((num_params,), lambda_), persistent=False)

    def forward(self) -> torch.Tensor:
        """Damping factors, (6,)."""
        return self.lambda_
