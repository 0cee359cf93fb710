"""Batched COLMAP-style cameras with radial-tangential distortion and analytic Jacobians.

A :class:`Camera` wraps ``data (..., 10) = [w, h, fx, fy, cx, cy, k1, k2, p1, p2]``. Pixel
coordinates put (0, 0) at the centre of the top-left pixel, so ``cx, cy`` are COLMAP's minus 0.5;
the shift happens in :meth:`Camera.from_model` / :meth:`Camera.from_colmap` and is undone in
:meth:`Camera.to_colmap` / :meth:`Camera.colmap_params`; points cross the boundary through
:meth:`Camera.pixels_to_colmap` / :meth:`Camera.pixels_from_colmap`. Nowhere else.

Projection follows the reference (PixLoc as modified by DRAN): visible iff ``z > eps`` with
``eps = 1e-2``, ``z`` clamped to ``eps``; forward distortion
``x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)`` (and symmetric for ``y``), invalid
beyond the inflection point of the radial model; ``p = f x_d + c``; inside ``[0, size - 1]``.
"""

from __future__ import annotations

import torch

from .tensor_value import TensorValue, check_finite

__all__ = ["CAMERA_MODELS", "Camera"]

#: COLMAP model name -> number of COLMAP parameters.
CAMERA_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
_UNDISTORTED = ("SIMPLE_PINHOLE", "PINHOLE")


def _check_model(model: str) -> str:
    if model not in CAMERA_MODELS:
        raise ValueError(
            f"unsupported camera model {model!r}; supported: {', '.join(CAMERA_MODELS)}"
        )
    return model


def distort(xy: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward radial-tangential distortion of normalized points.

    Args:
        xy: normalized image points, (..., N, 2).
        dist: ``[k1, k2, p1, p2]``, (..., 4).

    Returns:
        distorted points (..., N, 2) and validity (..., N): false beyond the radial inflection
        point of a "limited" model.
    """
    k1, k2, p1, p2 = dist.unsqueeze(-2).unbind(-1)  # each (..., 1)
    x, y = xy.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    disc = 9 * k1 * k1 - 20 * k2
    limited = ((k2 > 0) & (disc > 0)) | ((k2 <= 0) & (k1 > 0))
    one = torch.ones_like(k1)
    limit_k2 = (disc.clamp(min=0).sqrt() - 3 * k1) / (10 * torch.where(k2 > 0, k2, one))
    limit_k1 = 1 / (3 * torch.where(k1 != 0, k1, one))
    limit = torch.where(k2 > 0, limit_k2, limit_k1).abs()
    valid = ~limited | (r2 < limit)
    return torch.stack([xd, yd], -1), valid


def J_distort(xy: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Jacobian of :func:`distort` w.r.t. the normalized point, (..., N, 2, 2)."""
    k1, k2, p1, p2 = dist.unsqueeze(-2).unbind(-1)
    x, y = xy.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    d_radial = 2 * (k1 + 2 * k2 * r2)  # d(radial)/d(r2) * 2
    xy_term = x * y * d_radial + 2 * p1 * x + 2 * p2 * y
    J_xx = radial + x * x * d_radial + 2 * p1 * y + 6 * p2 * x
    J_yy = radial + y * y * d_radial + 2 * p2 * x + 6 * p1 * y
    return torch.stack([J_xx, xy_term, xy_term, J_yy], -1).unflatten(-1, (2, 2))


class Camera(TensorValue):
    """Batched camera ``data (..., 10) = [w, h, fx, fy, cx, cy, k1, k2, p1, p2]``.

    Args:
        data: camera vectors, (..., 10), principal point in the pixel-centre convention.
        model: COLMAP model name for the whole batch, or None to pick the simplest one that fits
            when converting back to COLMAP.
    """

    __slots__ = ("_model", "data")
    _event_dims = (1,)
    eps = 1e-2

    def __init__(self, data: torch.Tensor, model: str | None = None):
        if data.shape[-1:] != (10,):
            raise ValueError(
                f"Camera expects data (..., 10) = [w, h, fx, fy, cx, cy, k1, k2, p1, p2]; "
                f"got {tuple(data.shape)}"
            )
        self.data = data
        self._model = None if model is None else _check_model(model)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_model(cls, model: str, width, height, params, dtype=torch.float64) -> Camera:
        """From a COLMAP model name and COLMAP-convention values.

        Args:
            model: one of :data:`CAMERA_MODELS`.
            width, height: image size, scalars or (...) tensors.
            params: the model's COLMAP parameters, (..., P), principal point with COLMAP's +0.5.
        """
        _check_model(model)
        params = torch.as_tensor(params, dtype=dtype)
        if params.shape[-1:] != (CAMERA_MODELS[model],):
            raise ValueError(
                f"camera model {model} expects {CAMERA_MODELS[model]} parameters; "
                f"got shape {tuple(params.shape)}"
            )
        check_finite("camera params", params)
        batch = params.shape[:-1]
        w = torch.as_tensor(width, dtype=dtype).expand(batch)
        h = torch.as_tensor(height, dtype=dtype).expand(batch)
        check_finite("camera size", torch.stack([w, h]))
        if (w <= 0).any() or (h <= 0).any():
            raise ValueError(f"camera size must be positive; got width {width}, height {height}")
        zero = torch.zeros_like(w)
        p = params.unbind(-1)
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            f = (p[0], p[0])
            c = (p[1], p[2])
            k = (*p[3:5], zero, zero)[:2]  # SIMPLE_PINHOLE: (0, 0); SIMPLE_RADIAL: (k, 0)
            tangential = (zero, zero)
        else:  # PINHOLE, OPENCV
            f, c = p[0:2], p[2:4]
            k = p[4:6] if model == "OPENCV" else (zero, zero)
            tangential = p[6:8] if model == "OPENCV" else (zero, zero)
        c = cls.pixels_from_colmap(torch.stack(c, -1)).unbind(-1)
        data = torch.stack([w, h, *f, *c, *k, *tangential], -1)
        return cls(data, model)

    @classmethod
    def from_colmap(cls, camera, dtype=torch.float64) -> Camera:
        """From a ``pycolmap.Camera``."""
        return cls.from_model(camera.model.name, camera.width, camera.height, camera.params, dtype)

    @classmethod
    def from_K(
        cls, K, width, height, dist=(0.0, 0.0, 0.0, 0.0), model: str | None = None
    ) -> Camera:
        """From an intrinsic matrix ``K (..., 3, 3)`` in our pixel convention (no shift), the
        image size and ``dist = (k1, k2, p1, p2)``; ``model`` as in :class:`Camera`."""
        K = torch.as_tensor(K, dtype=torch.float64)
        batch = K.shape[:-2]
        size = [torch.as_tensor(v, dtype=torch.float64).expand(batch) for v in (width, height)]
        intrinsics = [K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]]
        dist = torch.as_tensor(dist, dtype=torch.float64).expand(*batch, 4)
        return cls(torch.cat([torch.stack(size + intrinsics, -1), dist], -1), model)

    @staticmethod
    def pixels_to_colmap(p2d):
        """Pixel coordinates ``(..., 2)`` in COLMAP's convention (top-left corner at (0, 0))."""
        return p2d + 0.5

    @staticmethod
    def pixels_from_colmap(p2d):
        """COLMAP pixel coordinates ``(..., 2)`` in ours (centre of the top-left pixel at 0)."""
        return p2d - 0.5

    # ----------------------------------------------------------------- COLMAP
    @property
    def model(self) -> str:
        """COLMAP model name (given at construction, else the simplest one that fits)."""
        if self._model is not None:
            return self._model
        k1, k2, p1, p2 = self.dist.unbind(-1)
        fx, fy = self.f.unbind(-1)
        if (p1 != 0).any() or (p2 != 0).any():
            return "OPENCV"
        same_f = bool((fx == fy).all())
        if (k2 != 0).any():
            return "RADIAL" if same_f else "OPENCV"
        if (k1 != 0).any():
            return "SIMPLE_RADIAL" if same_f else "OPENCV"
        return "SIMPLE_PINHOLE" if same_f else "PINHOLE"

    def colmap_params(self) -> tuple[str, int, int, list[float]]:
        """``(model, width, height, params)`` of an unbatched camera in COLMAP's convention
        (principal point shifted back by +0.5), as in a query list line."""
        if self.shape != ():
            raise ValueError(f"needs an unbatched camera; got shape {self.shape}")
        w, h, fx, fy, cx, cy, k1, k2, p1, p2 = self.data.detach().cpu().double().tolist()
        cx, cy = self.pixels_to_colmap(cx), self.pixels_to_colmap(cy)
        model = self.model
        params = {
            "SIMPLE_PINHOLE": [fx, cx, cy],
            "PINHOLE": [fx, fy, cx, cy],
            "SIMPLE_RADIAL": [fx, cx, cy, k1],
            "RADIAL": [fx, cx, cy, k1, k2],
            "OPENCV": [fx, fy, cx, cy, k1, k2, p1, p2],
        }[model]
        return model, round(w), round(h), params

    def to_colmap(self, camera_id: int = 1):
        """A ``pycolmap.Camera`` (unbatched cameras only), principal point shifted back by +0.5."""
        import pycolmap

        model, width, height, params = self.colmap_params()
        return pycolmap.Camera(
            model=model, width=width, height=height, params=params, camera_id=camera_id
        )

    # ----------------------------------------------------------------- fields
    @property
    def size(self) -> torch.Tensor:
        """(w, h), (..., 2)."""
        return self.data[..., 0:2]

    @property
    def f(self) -> torch.Tensor:
        """(fx, fy), (..., 2)."""
        return self.data[..., 2:4]

    @property
    def c(self) -> torch.Tensor:
        """(cx, cy) in the pixel-centre convention, (..., 2)."""
        return self.data[..., 4:6]

    @property
    def dist(self) -> torch.Tensor:
        """(k1, k2, p1, p2), (..., 4)."""
        return self.data[..., 6:10]

    def _with(self, size, f, c) -> Camera:
        return Camera(torch.cat([size, f, c, self.dist], -1), self._model)

    def scale(self, s: float | torch.Tensor) -> Camera:
        """Resize by ``s`` (float or (..., 2)): size*s, f*s, c' = (c + 0.5) s - 0.5."""
        if isinstance(s, torch.Tensor):
            s = s.to(self.device, self.dtype)
            if s.ndim > 0 and s.shape[-1] != 2:
                raise ValueError(f"Camera.scale expects a float or (..., 2); got {tuple(s.shape)}")
        return self._with(self.size * s, self.f * s, (self.c + 0.5) * s - 0.5)

    def crop(self, left_top: torch.Tensor, size: torch.Tensor) -> Camera:
        """Crop to the window at ``left_top`` (..., 2) of ``size`` (..., 2) (w, h)."""
        left_top = torch.as_tensor(left_top, dtype=self.dtype, device=self.device)
        size = torch.as_tensor(size, dtype=self.dtype, device=self.device)
        return self._with(size.expand_as(self.size), self.f, self.c - left_top)

    # ----------------------------------------------------------------- projection
    def _distorted(self) -> bool:
        return self._model not in _UNDISTORTED

    def project(self, p3d_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project camera-frame points.

        Args:
            p3d_cam: points in the camera frame, (..., N, 3).

        Returns:
            p2d: pixel coordinates (..., N, 2); valid: (..., N), true iff ``z > eps``, inside
            the distortion's valid range and inside ``[0, size - 1]``.
        """
        z = p3d_cam[..., 2]
        visible = z > self.eps
        xy = p3d_cam[..., :2] / z.clamp(min=self.eps).unsqueeze(-1)
        valid = visible
        if self._distorted():
            xy, dist_valid = distort(xy, self.dist)
            valid = valid & dist_valid
        p2d = xy * self.f.unsqueeze(-2) + self.c.unsqueeze(-2)
        in_image = ((p2d >= 0) & (p2d <= self.size.unsqueeze(-2) - 1)).all(-1)
        return p2d, valid & in_image

    def J_project(self, p3d_cam: torch.Tensor) -> torch.Tensor:
        """d pixel / d camera-frame point, (..., N, 3) -> (..., N, 2, 3), distortion included."""
        x, y, z = p3d_cam.unbind(-1)
        z = z.clamp(min=self.eps)
        zero = torch.zeros_like(z)
        J_norm = torch.stack([1 / z, zero, -x / z**2, zero, 1 / z, -y / z**2], -1).unflatten(
            -1, (2, 3)
        )
        if self._distorted():
            xy = torch.stack([x / z, y / z], -1)
            J_norm = J_distort(xy, self.dist) @ J_norm
        return self.f.unsqueeze(-2).unsqueeze(-1) * J_norm

    def unproject(
        self, p2d: torch.Tensor, depth: torch.Tensor, num_iters: int = 10
    ) -> torch.Tensor:
        """Lift pixels (..., N, 2) at depths z (..., N) to camera-frame points (..., N, 3).

        Distortion is inverted by ``num_iters`` Gauss-Newton steps from the undistorted guess.
        """
        xy_d = (p2d - self.c.unsqueeze(-2)) / self.f.unsqueeze(-2)
        xy = xy_d
        if self._distorted():
            for _ in range(num_iters):
                residual = distort(xy, self.dist)[0] - xy_d
                step = torch.linalg.solve(J_distort(xy, self.dist), residual.unsqueeze(-1))
                xy = xy - step.squeeze(-1)
        return torch.cat([xy * depth.unsqueeze(-1), depth.unsqueeze(-1)], -1)

    # ----------------------------------------------------------------- TensorValue
    def _tensors(self) -> tuple[torch.Tensor]:
        return (self.data,)

    def _rebuild(self, tensors) -> Camera:
        return Camera(tensors[0], self._model)

    def __repr__(self) -> str:
        return f"Camera(model={self._model}, shape={tuple(self.shape)}, dtype={self.dtype})"
