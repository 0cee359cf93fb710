"""Differentiable feature-metric Levenberg-Marquardt pose optimizer (one pyramid level).

Given 3D points ``p3d`` with reference features ``F_ref`` and confidences ``W_ref``, and a query
feature map ``F_q`` with confidence map ``C_q``, it refines ``q_from_src`` (the pose mapping the
points' frame to the query camera) by minimising ``sum_n w_n rho(|F_q(pi(T p_n)) - F_ref_n|^2)``
(docs/reference.md §5.3-5.6):

* residual ``r = F_q(p) - F_ref``, gradients of ``F_q`` by central differences (docs/reference.md
§5.2); * weights ``rho'(|r|^2) * valid * W_ref * C_q(p)``, rho the scaled Cauchy cost (c = 0.1);
* ``g = sum w J^T r``, ``H = sum w J^T J`` with ``J = dF/dp * J_p2d_pose`` (reduced form: the C x 6
  Jacobian is never built, ``dF^T dF`` (2 x 2) and ``dF^T r`` (2,) are formed per point);
* ``H~ = H + diag(clamp(lambda * diag(H), min=1e-6))``, solved by batched ``cholesky_ex``;
* the left decoupled update of :meth:`Pose.retract`.

Failures are per element and cumulative (status codes :class:`LMStatus`): fewer than
``min_valid`` valid points, a singular system (no information on some DoF or a failed Cholesky)
or non-finite values; failed elements take zero steps from then on, so their pose is returned as
it was when they failed (unchanged when they fail at the first iteration). There is no host sync
in the loop except the early-stop check, in eval mode only, at ``i % 10 == 0``.

:meth:`FeatureMetricLM.covariance` evaluates the same system at a given pose (the final one of a
solve) without changing the solve: the Gauss-Newton Hessian ``H`` and the pose covariance
``sigma^2 H^-1`` (see :class:`LMCovariance`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import torch
from kornia.geometry.conversions import vector_to_skew_symmetric_matrix
from torch import nn

from ..geometry import Camera, J_p2d_pose, Pose, interpolate, sample_map
from .costs import FixedDamping, LearnedDamping, scaled_cauchy

__all__ = [
    "FeatureMetricLM",
    "JacobianFn",
    "LMCovariance",
    "LMLevel",
    "LMResult",
    "LMStatus",
    "analytic_jacobian",
    "autograd_jacobian",
    "normal_equations",
]


class LMStatus(IntEnum):
    """Per-element outcome of a solve; codes >= TOO_FEW_POINTS are failures."""

    CONVERGED = 0
    MAX_ITERS = 1
    TOO_FEW_POINTS = 2
    SINGULAR = 3
    NAN = 4


@dataclass(frozen=True)
class LMResult:
    """Result of one level.

    Attributes:
        pose: refined poses, (B,).
        status: :class:`LMStatus` codes, (B,) int64.
        cost: mean robust cost over valid points before each iteration run and at the final
            pose, (B, iters_run + 1).
        num_valid: valid points at the final pose, (B,).
    """

    pose: Pose
    status: torch.Tensor
    cost: torch.Tensor
    num_valid: torch.Tensor

    @property
    def failed(self) -> torch.Tensor:
        """(B,) bool: too few points, singular or NaN."""
        return self.status >= LMStatus.TOO_FEW_POINTS


@dataclass(frozen=True)
class LMLevel:
    """Inputs of one level (see :meth:`FeatureMetricLM.forward` for shapes).

    ``camera`` is the query camera at this level, e.g. ``camera.scale(1 / stride)``.
    """

    p3d: torch.Tensor
    F_ref: torch.Tensor
    W_ref: torch.Tensor
    F_q: torch.Tensor
    C_q: torch.Tensor
    camera: Camera
    mask: torch.Tensor | None = None

    def to(self, *args, **kwargs) -> LMLevel:
        """All tensors and the camera moved/cast like ``Tensor.to`` (the mask only moved)."""
        tensors = (self.p3d, self.F_ref, self.W_ref, self.F_q, self.C_q)
        p3d, F_ref, W_ref, F_q, C_q = (x.to(*args, **kwargs) for x in tensors)
        mask = None if self.mask is None else self.mask.to(p3d.device)
        return LMLevel(p3d, F_ref, W_ref, F_q, C_q, self.camera.to(*args, **kwargs), mask)


class _System(NamedTuple):
    """The Gauss-Newton system at one pose: gradient ``g (B, 6)``, Hessian ``H (B, 6, 6)``, and
    the residuals ``r (B, N, C)``, ``rho``, ``drho`` (``rho'``), the LM's weights ``rho' c`` and
    ``valid`` (each ``(B, N)``) it comes from."""

    g: torch.Tensor
    H: torch.Tensor
    r: torch.Tensor
    rho: torch.Tensor
    drho: torch.Tensor
    weights: torch.Tensor
    valid: torch.Tensor


@dataclass(frozen=True)
class LMCovariance:
    """The LM's system at one pose and the pose covariance it implies.

    The cost ``sum_n c_n rho(|r_n|^2)`` (``c_n`` the confidences ``W_ref * C_q``) is read as
    residuals ``r_n`` of ``C`` channels with variance ``sigma^2 / c_n`` per channel, downweighted
    by the robust weights ``rho'_n``. With ``w_n = rho'_n c_n`` (the LM's weights):

    * ``H = sum_n w_n J_n^T J_n``, the Gauss-Newton Hessian the LM solves with (undamped);
    * ``sigma^2 = sum_n w_n |r_n|^2 / (C sum_n rho'_n - 6)``, the residual variance (the sums
      over the valid points; the confidences' scale cancels in ``sigma^2 H^-1``);
    * ``covariance = sigma^2 H^-1``, in the tangent space of :meth:`Pose.retract` (translation
      first, left perturbation of the pose); inf where ``H`` is singular or there are fewer
      residuals than degrees of freedom.

    Attributes:
        hessian: (B, 6, 6); covariance: (B, 6, 6) float64; sigma2: (B,) float64;
        num_valid: (B,) valid points.
    """

    hessian: torch.Tensor
    covariance: torch.Tensor
    sigma2: torch.Tensor
    num_valid: torch.Tensor


#: ``(camera, pose, p3d, p3d_cam) -> J_p2d_pose (B, N, 2, 6)``, evaluated at ``pose``.
JacobianFn = Callable[[Camera, Pose, torch.Tensor, torch.Tensor], torch.Tensor]


def analytic_jacobian(
    camera: Camera, pose: Pose, p3d: torch.Tensor, p3d_cam: torch.Tensor
) -> torch.Tensor:
    """Closed-form ``J_p2d_pose`` at the current pose, (B, N, 2, 6)."""
    return J_p2d_pose(camera, p3d_cam)


def autograd_jacobian(
    camera: Camera, pose: Pose, p3d: torch.Tensor, p3d_cam: torch.Tensor
) -> torch.Tensor:
    """``J_p2d_pose`` by forward-mode autograd (a slow reference), (B, N, 2, 6).

    ``vmap`` over the batch of ``jacfwd`` over ``delta = (dt, dw)`` of
    ``camera.project(exp(dw) p3d_cam + dt)``, the retraction of :meth:`Pose.retract` applied to the
    camera-frame points, with ``exp`` as ``matrix_exp`` of the skew matrix (torch 2.13's forward
    mode turns float32 tangents of Kornia's Rodrigues formula into float64).
    """

    def project(delta, camera_data, points):
        dR = torch.linalg.matrix_exp(vector_to_skew_symmetric_matrix(delta[3:]))
        return Camera(camera_data, camera._model).project(points @ dR.T + delta[:3])[0]

    zero = torch.zeros(*pose.shape, 6, dtype=pose.dtype, device=pose.device)
    return torch.func.vmap(torch.func.jacfwd(project))(zero, camera.data, p3d_cam)


def normal_equations(
    r: torch.Tensor, dF: torch.Tensor, J_p2d: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient and Gauss-Newton Hessian of ``sum_n w_n |r_n|^2 / 2`` w.r.t. the pose update.

    Args:
        r: residuals, (B, N, C).
        dF: feature gradients w.r.t. the pixel, (B, N, C, 2).
        J_p2d: pixel Jacobian w.r.t. the pose update, (B, N, 2, 6).
        w: per-point weights, (B, N).

    Returns:
        g (B, 6) and H (B, 6, 6), equal to ``sum w J^T r`` and ``sum w J^T J`` for
        ``J = dF @ J_p2d``.
    """
    dF = dF.movedim(-1, 1)  # (B, 2, N, C), contiguous for interpolate's gradients
    dF_r = (dF * r.unsqueeze(1)).sum(-1)  # (B, 2, N)
    dF_dF = (dF.unsqueeze(2) * dF.unsqueeze(1)).sum(-1)  # (B, 2, 2, N)
    wJ = w[..., None, None] * J_p2d
    g = torch.einsum("bnid,bin->bd", wJ, dF_r)
    H = torch.einsum("bnid,bijn,bnje->bde", wJ, dF_dF, J_p2d)
    return g, H


class FeatureMetricLM(nn.Module):
    """One level of the learned LM optimizer; ``state_dict`` = ``{"dampingnet.const": (6,)}``.

    Args:
        num_iters: maximum iterations.
        pad: border of the query map inside which projections are invalid.
        loss_scale: scale ``c`` of the Cauchy cost.
        log_range: range of ``log10(lambda)`` of the learned damping.
        min_valid: fewer valid points than this fails the element.
        grad_stop, dt_stop, dR_stop: early-stop thresholds on ``|g|``, the translation step (scene
            units) and the rotation step (degrees).
        learned_damping: learn ``lambda`` per DoF; else use ``fixed_lambda``.
        fixed_lambda: the constant damping when ``learned_damping`` is False.
        jacobian_fn: computes ``J_p2d_pose``; the default is closed form.
    """

    def __init__(
        self,
        num_iters: int = 15,
        pad: int = 2,
        loss_scale: float = 0.1,
        log_range: tuple[float, float] = (-6.0, 5.0),
        min_valid: int = 10,
        grad_stop: float = 1e-4,
        dt_stop: float = 5e-3,
        dR_stop: float = 5e-2,
        learned_damping: bool = True,
        fixed_lambda: float = 1e-2,
        jacobian_fn: JacobianFn = analytic_jacobian,
    ):
        super().__init__()
        if num_iters < 1 or pad < 0 or min_valid < 1 or loss_scale <= 0:
            raise ValueError(
                f"FeatureMetricLM expects num_iters >= 1, pad >= 0, min_valid >= 1 and "
                f"loss_scale > 0; got {num_iters}, {pad}, {min_valid}, {loss_scale}"
            )
        self.num_iters, self.pad, self.loss_scale = num_iters, pad, loss_scale
        self.min_valid = min_valid
        self.grad_stop, self.dt_stop, self.dR_stop = grad_stop, dt_stop, dR_stop
        self.dampingnet = (
            LearnedDamping(log_range) if learned_damping else FixedDamping(fixed_lambda)
        )
        self.jacobian_fn = jacobian_fn

    def _residuals(self, pose, p3d, F_ref, W_ref, F_q, C_q, camera, mask, with_gradients):
        """Residuals (B, N, C), map gradients (B, N, C, 2) | None, rho, rho', weights, valid."""
        p3d_cam = pose.transform(p3d)
        p2d, visible = camera.project(p3d_cam)
        F_p, valid, dF = interpolate(F_q, p2d, self.pad, return_gradients=with_gradients)
        valid = valid & visible
        if mask is not None:
            valid = valid & mask
        r = F_p - F_ref
        rho, drho = scaled_cauchy(r.square().sum(-1), self.loss_scale)
        w_unc = torch.where(valid, W_ref * sample_map(C_q, p2d)[..., 0], 0)
        return r, dF, rho, drho, w_unc, valid, p3d_cam

    def _system(self, pose, inputs) -> _System:
        """The undamped Gauss-Newton system at ``pose`` (``inputs`` as :meth:`_inputs` gives
        them), the one every iteration solves and :meth:`covariance` inverts."""
        r, dF, rho, drho, w_unc, valid, p3d_cam = self._residuals(pose, *inputs, True)
        J_p2d = self.jacobian_fn(inputs[5], pose, inputs[0], p3d_cam)
        weights = drho * w_unc
        g, H = normal_equations(r, dF, J_p2d, weights)
        return _System(g, H, r, rho, drho, weights, valid)

    @staticmethod
    def _mean_cost(rho: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return torch.where(valid, rho, 0).sum(-1) / valid.sum(-1).clamp(min=1)

    def forward(
        self,
        p3d: torch.Tensor,
        F_ref: torch.Tensor,
        W_ref: torch.Tensor,
        F_q: torch.Tensor,
        C_q: torch.Tensor,
        camera: Camera,
        T_init: Pose,
        mask: torch.Tensor | None = None,
    ) -> LMResult:
        """Refine ``T_init`` (B,).

        Args:
            p3d: points in the source frame of ``T_init``, (B, N, 3).
            F_ref: L2-normalised reference features, (B, N, C).
            W_ref: reference confidences, (B, N).
            F_q: per-pixel L2-normalised query features, (B, C, H, W).
            C_q: query confidence map, (B, 1, H, W).
            camera: query camera at this level, (B,).
            T_init: initial ``q_from_src``, (B,).
            mask: optional extra validity of the points, (B, N) bool.
        """
        inputs, pose = self._inputs(p3d, F_ref, W_ref, F_q, C_q, camera, T_init, mask)
        dtype, device = F_q.dtype, F_q.device
        lambda_ = self.dampingnet().to(device, dtype)
        B = inputs[0].shape[0]
        failed = torch.zeros(B, dtype=torch.bool, device=device)
        status = torch.full((B,), int(LMStatus.MAX_ITERS), dtype=torch.long, device=device)
        costs = []
        for i in range(self.num_iters):
            system = self._system(pose, inputs)
            costs.append(self._mean_cost(system.rho, system.valid))
            delta, g, failed, status = self._damped_step(
                system.g, system.H, lambda_, system.valid, failed, status
            )
            pose = pose.retract(delta)

            # |dw| is the angle of exp(dw): the reference's T_delta.magnitude() without arccos
            dt, dR = delta[:, :3].norm(dim=-1), torch.rad2deg(delta[:, 3:].norm(dim=-1))
            stop = (g.norm(dim=-1) < self.grad_stop) | ((dt < self.dt_stop) & (dR < self.dR_stop))
            if not self.training and i % 10 == 0 and bool(stop.all()):
                break
        _, _, rho, _, _, valid, _ = self._residuals(pose, *inputs, False)
        costs.append(self._mean_cost(rho, valid))
        finite_pose = torch.isfinite(pose.R).flatten(1).all(-1) & torch.isfinite(pose.t).all(-1)
        status = torch.where(failed | ~stop, status, int(LMStatus.CONVERGED))
        status = torch.where(finite_pose, status, int(LMStatus.NAN))
        return LMResult(pose, status, torch.stack(costs, -1), valid.sum(-1))

    def _inputs(self, p3d, F_ref, W_ref, F_q, C_q, camera, T_init, mask):
        """The checked inputs on the device and dtype of ``F_q``: the tuple ``_residuals`` takes
        after the pose, and the pose."""
        self._check_inputs(p3d, F_ref, W_ref, F_q, C_q, camera, T_init, mask)
        dtype, device = F_q.dtype, F_q.device
        p3d, F_ref, W_ref = (x.to(device, dtype) for x in (p3d, F_ref, W_ref))
        camera, pose = camera.to(device, dtype), T_init.to(device, dtype)
        return (p3d, F_ref, W_ref, F_q, C_q, camera, mask), pose

    @torch.no_grad()
    def covariance(self, level: LMLevel, pose: Pose) -> LMCovariance:
        """The system and pose covariance at ``pose`` (B,) (e.g. ``forward(...).pose``) for the
        inputs ``level`` (the arguments of :meth:`forward` but the pose). See
        :class:`LMCovariance`."""
        inputs, pose = self._inputs(
            level.p3d,
            level.F_ref,
            level.W_ref,
            level.F_q,
            level.C_q,
            level.camera,
            pose,
            level.mask,
        )
        x = self._system(pose, inputs)
        dof = x.r.shape[-1] * torch.where(x.valid, x.drho, 0).double().sum(-1) - 6
        sigma2 = (x.weights * x.r.square().sum(-1)).double().sum(-1) / dof.clamp(min=1)
        L, info = torch.linalg.cholesky_ex(x.H.double())
        inverse = torch.cholesky_inverse(L)
        bad = (info != 0) | (dof <= 0) | ~torch.isfinite(sigma2)
        covariance = torch.where(bad[:, None, None], torch.inf, sigma2[:, None, None] * inverse)
        return LMCovariance(x.H, covariance, sigma2, x.valid.sum(-1))

    def _damped_step(self, g, H, lambda_, valid, failed, status):
        """The LM step (B, 6) from g (B, 6) and H (B, 6, 6), with the failure bookkeeping.

        Returns the step, g with failed elements zeroed, and the updated failed mask and status.
        """
        eye = torch.eye(6, device=H.device, dtype=H.dtype).expand_as(H)
        diag = H.diagonal(dim1=-2, dim2=-1)
        H_damped = H + torch.diag_embed((lambda_ * diag).clamp(min=1e-6))
        not_finite = ~(torch.isfinite(g).all(-1) & torch.isfinite(H).flatten(1).all(-1))
        too_few = valid.sum(-1) < self.min_valid
        probe = torch.where(not_finite[:, None, None], eye, H_damped.detach())
        no_information = diag.detach().amin(-1) <= torch.finfo(H.dtype).tiny
        singular = (torch.linalg.cholesky_ex(probe).info != 0) | no_information
        code = torch.where(not_finite, int(LMStatus.NAN), int(LMStatus.TOO_FEW_POINTS))
        code = torch.where(not_finite | too_few, code, int(LMStatus.SINGULAR))
        new_fail = ~failed & (not_finite | too_few | singular)
        status = torch.where(new_fail, code, status)
        failed = failed | new_fail
        L = torch.linalg.cholesky_ex(torch.where(failed[:, None, None], eye, H_damped)).L
        g = torch.where(failed[:, None], 0, g)
        return -torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1), g, failed, status

    @staticmethod
    def _check_inputs(p3d, F_ref, W_ref, F_q, C_q, camera, T_init, mask) -> None:
        if p3d.ndim != 3 or p3d.shape[-1] != 3:
            raise ValueError(f"p3d must be (B, N, 3); got {tuple(p3d.shape)}")
        B, N = p3d.shape[:2]
        if F_q.ndim != 4 or F_q.shape[0] != B:
            raise ValueError(f"F_q must be (B={B}, C, H, W); got {tuple(F_q.shape)}")
        C, H, W = F_q.shape[1:]
        expected = {
            "F_ref": (F_ref, (B, N, C)),
            "W_ref": (W_ref, (B, N)),
            "C_q": (C_q, (B, 1, H, W)),
        }
        if mask is not None:
            expected["mask"] = (mask, (B, N))
        for name, (x, shape) in expected.items():
            if tuple(x.shape) != shape:
                raise ValueError(f"{name} must be {shape}; got {tuple(x.shape)}")
        if mask is not None and mask.dtype != torch.bool:
            raise ValueError(f"mask must be bool; got {mask.dtype}")
        for name, obj in (("camera", camera), ("T_init", T_init)):
            if tuple(obj.shape) != (B,):
                raise ValueError(f"{name} must have batch shape ({B},); got {tuple(obj.shape)}")
