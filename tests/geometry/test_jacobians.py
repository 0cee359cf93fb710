"""Analytic Jacobians against autograd, float64, relative error < 1e-6, every camera model."""

import pytest
import torch
from torch.autograd.functional import jacobian

from dran_lightning.geometry import CAMERA_MODELS, Camera, J_p2d_pose, Pose

from .conftest import MODEL_PARAMS

B, N = 3, 40


def setup(model, identity, seed=0):
    gen = torch.Generator().manual_seed(seed)
    params = torch.tensor(MODEL_PARAMS[model], dtype=torch.float64).expand(B, -1)
    camera = Camera.from_model(model, 640, 480, params)
    if identity:
        pose = Pose.identity(B, dtype=torch.float64)
    else:
        aa = torch.randn(B, 3, generator=gen, dtype=torch.float64) * 0.3
        pose = Pose.from_aa(aa, torch.randn(B, 3, generator=gen, dtype=torch.float64) * 0.2)
    xy = (torch.rand(B, N, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.8
    z = 1 + 3 * torch.rand(B, N, 1, generator=gen, dtype=torch.float64)
    p3d_cam = torch.cat([xy * z, z], -1)
    return camera, pose, pose.inv().transform(p3d_cam)  # points in the world frame


def relative_error(analytic, numeric):
    return ((analytic - numeric).abs().max() / numeric.abs().max()).item()


@pytest.mark.parametrize("identity", [False, True], ids=["random", "identity"])
@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_J_p2d_pose_matches_autograd(model, identity):
    camera, pose, p3d = setup(model, identity)
    p3d_cam = pose.transform(p3d)
    assert camera.project(p3d_cam)[1].all()
    J = J_p2d_pose(camera, p3d_cam)
    assert J.shape == (B, N, 2, 6)

    def project_updated(delta):  # (B, 6) -> (B, N, 2)
        return camera.project(pose.retract(delta).transform(p3d))[0]

    J_auto = jacobian(project_updated, torch.zeros(B, 6, dtype=torch.float64))  # (B,N,2,B,6)
    J_auto = torch.stack([J_auto[b, :, :, b] for b in range(B)])
    assert relative_error(J, J_auto) < 1e-6


@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_J_project_matches_autograd(model):
    camera, pose, p3d = setup(model, identity=False, seed=1)
    p3d_cam = pose.transform(p3d)
    J = camera.J_project(p3d_cam)
    J_auto = jacobian(lambda x: camera.project(x)[0].sum(0), p3d_cam)  # (N, 2, B, N, 3)
    J_auto = torch.stack([torch.stack([J_auto[n, :, b, n] for n in range(N)]) for b in range(B)])
    assert relative_error(J, J_auto) < 1e-6


def test_J_project_clamps_depth_like_the_projection():
    camera = Camera.from_model("SIMPLE_PINHOLE", 640, 480, [500.0, 320.0, 240.0])
    near = torch.tensor([[0.001, 0.002, 1e-3]], dtype=torch.float64)
    J = camera.J_project(near)
    clamped = near.clone()
    clamped[..., 2] = camera.eps
    torch.testing.assert_close(J, camera.J_project(clamped))
    assert torch.isfinite(J).all()
