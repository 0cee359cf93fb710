"""Differentiable feature-metric Levenberg-Marquardt pose optimization."""

from .coarse_to_fine import coarse_to_fine
from .costs import FixedDamping, LearnedDamping, scaled_cauchy
from .lm import (
    FeatureMetricLM,
    JacobianFn,
    LMCovariance,
    LMLevel,
    LMResult,
    LMStatus,
    analytic_jacobian,
    autograd_jacobian,
    normal_equations,
)

__all__ = [
    "FeatureMetricLM",
    "FixedDamping",
    "JacobianFn",
    "LMCovariance",
    "LMLevel",
    "LMResult",
    "LMStatus",
    "LearnedDamping",
    "analytic_jacobian",
    "autograd_jacobian",
    "coarse_to_fine",
    "normal_equations",
    "scaled_cauchy",
]
