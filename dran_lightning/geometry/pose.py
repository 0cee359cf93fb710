"""Rigid transforms as batched tensor values.

A :class:`Pose` holds a rotation ``R`` of shape ``(..., 3, 3)`` and a translation ``t`` of shape
``(..., 3)`` and maps points as ``x' = R x + t``. Used as a camera pose it is world-to-camera
(``cam_from_world``). Quaternions are (w, x, y, z) everywhere in this API; pycolmap's (x, y, z, w)
is converted in :meth:`Pose.from_pycolmap` / :meth:`Pose.to_pycolmap` only.

Pose 6-vectors are translation first: ``(tx, ty, tz, wx, wy, wz)``. The one retraction of the
library is :meth:`Pose.retract`, the reference's decoupled left update
``R <- exp(w) R, t <- exp(w) t + dt``.
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.geometry.conversions import (
    axis_angle_to_rotation_matrix,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
)

from .tensor_value import TensorValue, check_finite

__all__ = ["Pose", "so3_exp"]


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula (Kornia), with a Taylor branch near zero and finite gradients there.

    Args:
        omega: axis-angle vectors, (..., 3).

    Returns:
        rotation matrices, (..., 3, 3).
    """
    return axis_angle_to_rotation_matrix(omega)


class Pose(TensorValue):
    """Batched rigid transform ``x -> R x + t``.

    Args:
        R: rotation matrices, (..., 3, 3).
        t: translations, (..., 3), same batch shape and dtype as ``R``.
    """

    __slots__ = ("R", "t")
    _event_dims = (2, 1)

    def __init__(self, R: torch.Tensor, t: torch.Tensor):
        if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,) or R.shape[:-2] != t.shape[:-1]:
            raise ValueError(
                f"Pose expects R (..., 3, 3) and t (..., 3) with the same batch shape; "
                f"got R {tuple(R.shape)} and t {tuple(t.shape)}"
            )
        if R.dtype != t.dtype or R.device != t.device:
            raise ValueError(
                f"Pose expects R and t on one dtype/device; got {R.dtype}/{R.device} "
                f"and {t.dtype}/{t.device}"
            )
        self.R = R
        self.t = t

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_Rt(cls, R: torch.Tensor, t: torch.Tensor) -> Pose:
        """From rotation (..., 3, 3) and translation (..., 3)."""
        return cls(R, t)

    @classmethod
    def from_matrix(cls, T: torch.Tensor) -> Pose:
        """From homogeneous matrices (..., 4, 4) (or (..., 3, 4))."""
        if T.shape[-2:] not in ((4, 4), (3, 4)):
            raise ValueError(f"Pose.from_matrix expects (..., 4, 4); got {tuple(T.shape)}")
        return cls(T[..., :3, :3], T[..., :3, 3])

    @classmethod
    def from_aa(cls, aa: torch.Tensor, t: torch.Tensor) -> Pose:
        """From axis-angle (..., 3) and translation (..., 3); the translation is used as is."""
        if aa.shape[-1:] != (3,):
            raise ValueError(f"Pose.from_aa expects aa (..., 3); got {tuple(aa.shape)}")
        return cls(so3_exp(aa), t)

    @classmethod
    def from_colmap(cls, qvec_wxyz: torch.Tensor, tvec: torch.Tensor) -> Pose:
        """From COLMAP quaternions (..., 4) in (w, x, y, z) order and translations (..., 3)."""
        qvec_wxyz, tvec = torch.as_tensor(qvec_wxyz), torch.as_tensor(tvec)
        if qvec_wxyz.shape[-1:] != (4,) or tvec.shape[-1:] != (3,):
            raise ValueError(
                f"Pose.from_colmap expects qvec (..., 4) wxyz and tvec (..., 3); got "
                f"{tuple(qvec_wxyz.shape)} and {tuple(tvec.shape)}"
            )
        check_finite("qvec", qvec_wxyz)
        check_finite("tvec", tvec)
        norm = qvec_wxyz.norm(dim=-1, keepdim=True)
        if (norm < 1e-8).any():
            raise ValueError(f"Pose.from_colmap got a zero quaternion: {qvec_wxyz}")
        R = quaternion_to_rotation_matrix(qvec_wxyz / norm)
        return cls(R, tvec.to(R.dtype))

    @classmethod
    def from_pycolmap(cls, rigid3d, dtype: torch.dtype = torch.float64) -> Pose:
        """From a ``pycolmap.Rigid3d`` (quaternion stored x, y, z, w)."""
        xyzw = np.asarray(rigid3d.rotation.quat, dtype=np.float64)
        qvec = torch.from_numpy(np.r_[xyzw[3], xyzw[:3]]).to(dtype)
        tvec = torch.from_numpy(np.asarray(rigid3d.translation, dtype=np.float64)).to(dtype)
        return cls.from_colmap(qvec, tvec)

    @classmethod
    def identity(
        cls, *batch_shape: int, device: torch.device | str | None = None, dtype=torch.float32
    ) -> Pose:
        """The identity transform with the given batch shape."""
        R = torch.eye(3, device=device, dtype=dtype).expand(*batch_shape, 3, 3).clone()
        return cls(R, torch.zeros(*batch_shape, 3, device=device, dtype=dtype))

    # ----------------------------------------------------------------- conversions
    def matrix(self) -> torch.Tensor:
        """Homogeneous matrices, (..., 4, 4)."""
        T = torch.zeros(*self.shape, 4, 4, device=self.device, dtype=self.dtype)
        T[..., :3, :3] = self.R
        T[..., :3, 3] = self.t
        T[..., 3, 3] = 1
        return T

    def to_colmap(self) -> tuple[torch.Tensor, torch.Tensor]:
        """COLMAP (qvec (..., 4) wxyz with w >= 0, tvec (..., 3))."""
        q = rotation_matrix_to_quaternion(self.R.contiguous())
        q = torch.where(q[..., :1] < 0, -q, q)
        return q / q.norm(dim=-1, keepdim=True), self.t

    def to_pycolmap(self):
        """A ``pycolmap.Rigid3d`` (unbatched poses only)."""
        import pycolmap

        if self.shape != ():
            raise ValueError(f"Pose.to_pycolmap needs an unbatched pose; got shape {self.shape}")
        q, t = self.to_colmap()
        q = q.detach().cpu().double().numpy()
        xyzw = np.r_[q[1:], q[0]]
        return pycolmap.Rigid3d(pycolmap.Rotation3d(xyzw), t.detach().cpu().double().numpy())

    # ----------------------------------------------------------------- algebra
    def inv(self) -> Pose:
        """Inverse transform ``(R^T, -R^T t)``."""
        R_inv = self.R.transpose(-1, -2)
        return Pose(R_inv, -(R_inv @ self.t.unsqueeze(-1)).squeeze(-1))

    def __matmul__(self, other: Pose) -> Pose:
        """Composition: ``(a @ b)(x) = a(b(x))``; batch shapes broadcast."""
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(self.R @ other.R, self.t + (self.R @ other.t.unsqueeze(-1)).squeeze(-1))

    def transform(self, p3d: torch.Tensor) -> torch.Tensor:
        """Apply the transform to points (..., N, 3) -> (..., N, 3)."""
        if p3d.shape[-1] != 3:
            raise ValueError(f"Pose.transform expects points (..., N, 3); got {tuple(p3d.shape)}")
        return p3d @ self.R.transpose(-1, -2) + self.t.unsqueeze(-2)

    def retract(self, delta: torch.Tensor) -> Pose:
        """Left decoupled update by ``delta = (dt, dw)`` (..., 6), translation first.

        ``R <- exp(dw) R`` and ``t <- exp(dw) t + dt``; at ``delta = 0`` its derivative of the
        transformed point ``x`` is ``[I | -[x]x]`` (see :func:`J_p2d_pose`).
        """
        dR = so3_exp(delta[..., 3:])
        return Pose(dR @ self.R, (dR @ self.t.unsqueeze(-1)).squeeze(-1) + delta[..., :3])

    def magnitude(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotation angle in degrees (...,) and translation norm (...,)."""
        trace = self.R.diagonal(dim1=-2, dim2=-1).sum(-1)
        cos = torch.clamp((trace - 1) / 2, -1, 1)
        return torch.rad2deg(torch.acos(cos)), self.t.norm(dim=-1)

    # ----------------------------------------------------------------- TensorValue
    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.R, self.t

    def _rebuild(self, tensors) -> Pose:
        return Pose(*tensors)
