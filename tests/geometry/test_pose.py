import math

import numpy as np
import pycolmap
import pytest
import torch
from kornia.geometry.liegroup import Se3, So3

from dran_lightning.geometry import Pose

DTYPES = [torch.float32, torch.float64]


def random_pose(*shape, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return Pose.from_aa(
        torch.randn(*shape, 3, generator=gen, dtype=dtype),
        torch.randn(*shape, 3, generator=gen, dtype=dtype),
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_algebra_matches_matrices(dtype):
    a, b = random_pose(4, dtype=dtype, seed=1), random_pose(4, dtype=dtype, seed=2)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close((a @ b).matrix(), a.matrix() @ b.matrix(), atol=tol, rtol=tol)
    torch.testing.assert_close(a.inv().matrix(), torch.linalg.inv(a.matrix()), atol=tol, rtol=tol)
    p = torch.randn(4, 7, 3, dtype=dtype)
    expected = (a.matrix()[:, None, :3, :3] @ p[..., None])[..., 0] + a.t[:, None]
    torch.testing.assert_close(a.transform(p), expected, atol=tol, rtol=tol)
    torch.testing.assert_close(
        (a @ b).transform(p), a.transform(b.transform(p)), atol=tol, rtol=tol
    )


def test_from_aa_matches_kornia_so3_and_matrix_round_trip():
    aa = torch.randn(5, 3, dtype=torch.float64)
    pose = Pose.from_aa(aa, torch.zeros(5, 3, dtype=torch.float64))
    torch.testing.assert_close(pose.R, So3.exp(aa).matrix())
    back = Pose.from_matrix(pose.matrix())
    torch.testing.assert_close(back.R, pose.R)
    torch.testing.assert_close(back.t, pose.t)


def test_retract_is_the_decoupled_left_update():
    pose = random_pose(3, seed=3)
    delta = torch.randn(3, 6, dtype=torch.float64) * 0.1
    step = Pose.from_aa(delta[:, 3:], delta[:, :3])
    updated = pose.retract(delta)
    torch.testing.assert_close(updated.matrix(), (step @ pose).matrix())
    unchanged = pose.retract(torch.zeros(3, 6, dtype=torch.float64))
    assert torch.equal(unchanged.R, pose.R) and torch.equal(unchanged.t, pose.t)


def test_magnitude_in_degrees_and_distance():
    axis = torch.tensor([[0.0, 0.6, 0.8]], dtype=torch.float64)
    pose = Pose.from_aa(axis * math.radians(30), torch.tensor([[3.0, 4.0, 0.0]]).double())
    deg, dist = pose.magnitude()
    torch.testing.assert_close(deg, torch.tensor([30.0], dtype=torch.float64))
    torch.testing.assert_close(dist, torch.tensor([5.0], dtype=torch.float64))
    deg0, _ = Pose.identity(2).magnitude()
    assert torch.equal(deg0, torch.zeros(2))


def test_colmap_round_trip_and_kornia_quaternion_order():
    pose = random_pose(6, seed=4)
    q, t = pose.to_colmap()
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(6, dtype=torch.float64))
    back = Pose.from_colmap(q, t)
    torch.testing.assert_close(back.R, pose.R)
    kornia_pose = Se3.from_qxyz(torch.cat([q, t], -1))
    torch.testing.assert_close(kornia_pose.matrix(), pose.matrix())


def test_pycolmap_rigid3d_round_trip():
    xyzw = np.array([0.1, -0.2, 0.3, 0.9])
    rigid = pycolmap.Rigid3d(
        pycolmap.Rotation3d(xyzw / np.linalg.norm(xyzw)), np.array([1.0, 2, 3])
    )
    pose = Pose.from_pycolmap(rigid)
    np.testing.assert_allclose(pose.matrix()[:3].numpy(), rigid.matrix(), atol=1e-12)
    x = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(pose.transform(torch.from_numpy(x)[None])[0].numpy(), rigid * x)
    back = pose.to_pycolmap()
    np.testing.assert_allclose(back.matrix(), rigid.matrix(), atol=1e-12)


def test_real_gt_poses_match_pycolmap(middlebury_cameras):
    for row in middlebury_cameras:
        qvec, tvec = np.asarray(row[7:11]), np.asarray(row[11:14])
        pose = Pose.from_colmap(torch.from_numpy(qvec), torch.from_numpy(tvec))
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[qvec[1:], qvec[0]]), tvec)
        np.testing.assert_allclose(pose.matrix()[:3].numpy(), rigid.matrix(), atol=1e-9)
        q, _ = pose.to_colmap()
        np.testing.assert_allclose(q.numpy(), qvec * np.sign(qvec[0]), atol=1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_batch_plumbing(dtype):
    pose = random_pose(4, 2, dtype=dtype)
    assert pose.shape == (4, 2) and pose.dtype == dtype and len(pose) == 4
    assert pose[1].shape == (2,) and pose[1, 0].shape == ()
    torch.testing.assert_close(pose[1, 0].R, pose.R[1, 0])
    assert pose[..., 1].shape == (4,) and torch.equal(pose[..., 1].t, pose.t[:, 1])
    mask = torch.tensor([True, False, True, False])
    assert pose[mask].shape == (2, 2) and torch.equal(pose[mask].R, pose.R[mask])
    assert Pose.stack([pose, pose]).shape == (2, 4, 2)
    assert Pose.stack([pose, pose], dim=-1).shape == (4, 2, 2)
    assert Pose.cat([pose, pose], dim=1).shape == (4, 4)
    assert pose.unsqueeze(-1).shape == (4, 2, 1)
    assert Pose.identity(3, dtype=dtype).unsqueeze(0).expand(5, 3).shape == (5, 3)
    assert pose.double().dtype == torch.float64 and pose.float().dtype == torch.float32
    grad_pose = Pose(pose.R.requires_grad_(), pose.t)
    assert not grad_pose.detach().R.requires_grad
    identity = Pose.identity(2, 3, dtype=dtype)
    assert torch.equal(identity.matrix(), torch.eye(4, dtype=dtype).expand(2, 3, 4, 4))


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match=r"R \(\.\.\., 3, 3\)"):
        Pose(torch.eye(3), torch.zeros(4))
    with pytest.raises(ValueError, match="same batch shape"):
        Pose(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="dtype"):
        Pose(torch.eye(3), torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        Pose.from_colmap(torch.tensor([float("nan"), 0, 0, 0]), torch.zeros(3))
    with pytest.raises(ValueError, match="zero quaternion"):
        Pose.from_colmap(torch.zeros(4), torch.zeros(3))
    with pytest.raises(ValueError, match="wxyz"):
        Pose.from_colmap(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="4, 4"):
        Pose.from_matrix(torch.eye(3))
    with pytest.raises(ValueError, match="unbatched"):
        Pose.identity(2).to_pycolmap()
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        Pose.identity().transform(torch.zeros(5, 2))
