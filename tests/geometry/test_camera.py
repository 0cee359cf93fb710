import numpy as np
import pycolmap
import pytest
import torch

from dran_lightning.geometry import CAMERA_MODELS, Camera

from .conftest import MODEL_PARAMS


def points_in_view(n=200, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    xy = (torch.rand(n, 2, generator=gen, dtype=dtype) - 0.5) * torch.tensor(
        [1.0, 0.8], dtype=dtype
    )
    z = 1 + 3 * torch.rand(n, 1, generator=gen, dtype=dtype)
    return torch.cat([xy * z, z], -1)


@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_colmap_round_trip_and_projection_match_pycolmap(model):
    colmap = pycolmap.Camera(model=model, width=640, height=480, params=MODEL_PARAMS[model])
    camera = Camera.from_colmap(colmap)
    assert camera.model == model and camera.shape == ()
    back = camera.to_colmap(camera_id=7)
    assert back.model.name == model and back.camera_id == 7
    assert (back.width, back.height) == (640, 480)
    np.testing.assert_allclose(back.params, MODEL_PARAMS[model], rtol=1e-12)
    p3d = points_in_view()
    p2d, valid = camera.project(p3d)
    assert valid.all()
    expected = colmap.img_from_cam(p3d.numpy()) - 0.5  # COLMAP's pixel convention is +0.5
    np.testing.assert_allclose(p2d.numpy(), expected, atol=1e-9)


@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_project_unproject_round_trip(model):
    camera = Camera.from_model(model, 640, 480, torch.tensor(MODEL_PARAMS[model]).expand(3, -1))
    p3d = points_in_view().expand(3, -1, -1)
    p2d, _ = camera.project(p3d)
    back = camera.unproject(p2d, p3d[..., 2])
    torch.testing.assert_close(back, p3d, atol=1e-9, rtol=1e-9)


def test_pixel_convention_scale_and_crop_rules():
    camera = Camera.from_model("PINHOLE", 640, 480, [500.0, 510.0, 320.0, 240.0])
    torch.testing.assert_close(camera.c, torch.tensor([319.5, 239.5], dtype=torch.float64))
    half = camera.scale(0.5)
    expected = [320, 240, 250, 255, (319.5 + 0.5) * 0.5 - 0.5, (239.5 + 0.5) * 0.5 - 0.5]
    torch.testing.assert_close(half.data[:6], torch.tensor(expected, dtype=torch.float64))
    anisotropic = camera.scale(torch.tensor([0.5, 0.25]))
    torch.testing.assert_close(anisotropic.size, torch.tensor([320.0, 120.0], dtype=torch.float64))
    torch.testing.assert_close(anisotropic.f, torch.tensor([250.0, 127.5], dtype=torch.float64))
    # the centre of a 4x4 block of pixels projects to the centre of the pooled pixel
    p3d = torch.tensor([[1.5, 1.5, 500.0]], dtype=torch.float64)  # near the principal point
    full, _ = camera.project(p3d)
    quarter, _ = camera.scale(0.25).project(p3d)
    torch.testing.assert_close(quarter, (full + 0.5) / 4 - 0.5)
    crop = camera.crop(torch.tensor([100.0, 50.0]), torch.tensor([200.0, 100.0]))
    torch.testing.assert_close(crop.size, torch.tensor([200.0, 100.0], dtype=torch.float64))
    torch.testing.assert_close(crop.c, torch.tensor([219.5, 189.5], dtype=torch.float64))
    assert crop.model == "PINHOLE" and half.model == "PINHOLE"
    torch.testing.assert_close(crop.project(p3d)[0], full - torch.tensor([100.0, 50.0]).double())


def test_validity_mask():
    camera = Camera.from_model("SIMPLE_PINHOLE", 640, 480, [500.0, 320.0, 240.0])
    p3d = torch.tensor(
        [
            [0.0, 0.0, 2.0],  # centre: valid
            [0.0, 0.0, -2.0],  # behind
            [0.0, 0.0, 0.005],  # in front but z <= eps = 1e-2
            [2.0, 0.0, 1.0],  # right of the image
            [-0.639, -0.479, 1.0],  # pixel (-0.5 + 0.5 ...) just inside the top-left corner
            [-0.641, 0.0, 1.0],  # just left of x = 0
        ],
        dtype=torch.float64,
    )
    _, valid = camera.project(p3d)
    assert valid.tolist() == [True, False, False, False, True, False]


def test_distortion_validity_limit():
    k1 = 0.5  # k2 = 0 and k1 > 0: "limited", valid iff r^2 < 1 / (3 k1)
    camera = Camera.from_model("SIMPLE_RADIAL", 640, 480, [100.0, 320.0, 240.0, k1])
    r_limit = (1 / (3 * k1)) ** 0.5
    p3d = torch.tensor([[0.99 * r_limit, 0, 1], [1.01 * r_limit, 0, 1]], dtype=torch.float64)
    _, valid = camera.project(p3d)
    assert valid.tolist() == [True, False]
    k1, k2 = -0.3, 0.1  # k2 > 0 and 9 k1^2 - 20 k2 < 0: not limited
    camera = Camera.from_model("RADIAL", 640, 480, [100.0, 320.0, 240.0, k1, k2])
    assert camera.project(torch.tensor([[1.5, 0, 1]], dtype=torch.float64))[1].all()
    k1, k2 = -0.6, 0.01  # k2 > 0 and 9 k1^2 - 20 k2 > 0: limited, the reference's root
    r2_limit = abs((np.sqrt(9 * k1**2 - 20 * k2) - 3 * k1) / (10 * k2))
    camera = Camera.from_model("RADIAL", 4000, 4000, [10.0, 2000.0, 2000.0, k1, k2])
    r = np.sqrt(r2_limit)
    p3d = torch.tensor([[0.99 * r, 0, 1], [1.01 * r, 0, 1]], dtype=torch.float64)
    assert camera.project(p3d)[1].tolist() == [True, False]


def test_model_inferred_from_data():
    cases = {
        "SIMPLE_PINHOLE": [500, 500, 0, 0, 0, 0],
        "PINHOLE": [500, 501, 0, 0, 0, 0],
        "SIMPLE_RADIAL": [500, 500, 0.1, 0, 0, 0],
        "RADIAL": [500, 500, 0.1, 0.2, 0, 0],
        "OPENCV": [500, 500, 0, 0, 0.001, 0],
    }
    for model, (fx, fy, k1, k2, p1, p2) in cases.items():
        data = torch.tensor([640, 480, fx, fy, 319.5, 239.5, k1, k2, p1, p2], dtype=torch.float64)
        assert Camera(data).model == model
        assert Camera(data).to_colmap().model.name == model


def test_batch_plumbing():
    camera = Camera.from_model(
        "OPENCV", 640, 480, torch.tensor(MODEL_PARAMS["OPENCV"]).expand(4, 8)
    )
    assert camera.shape == (4,) and len(camera) == 4 and camera[2].shape == ()
    assert Camera.stack([camera, camera]).shape == (2, 4)
    assert camera.unsqueeze(-1).shape == (4, 1) and camera[0].expand(3).shape == (3,)
    assert camera.float().dtype == torch.float32 and camera.float().model == "OPENCV"
    p3d = points_in_view(dtype=torch.float32).expand(4, -1, -1)
    p2d, valid = camera.float().project(p3d)
    assert p2d.shape == (4, 200, 2) and valid.shape == (4, 200)
    assert camera.float().J_project(p3d).shape == (4, 200, 2, 3)


def test_real_cameras_round_trip(middlebury_cameras):
    for _, w, h, fx, fy, cx, cy, *_ in middlebury_cameras:
        colmap = pycolmap.Camera(
            model="PINHOLE", width=int(w), height=int(h), params=[fx, fy, cx, cy]
        )
        camera = Camera.from_colmap(colmap)
        torch.testing.assert_close(
            camera.c, torch.tensor([cx - 0.5, cy - 0.5], dtype=torch.float64)
        )
        np.testing.assert_allclose(camera.to_colmap().params, colmap.params)
        p3d = points_in_view()
        np.testing.assert_allclose(
            camera.project(p3d)[0].numpy() + 0.5, colmap.img_from_cam(p3d.numpy()), atol=1e-9
        )


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match=r"unsupported camera model 'FISHEYE'.*SIMPLE_PINHOLE"):
        Camera.from_model("FISHEYE", 640, 480, [500.0, 320.0, 240.0, 0.0])
    with pytest.raises(ValueError, match="PINHOLE expects 4 parameters"):
        Camera.from_model("PINHOLE", 640, 480, [500.0, 320.0, 240.0])
    with pytest.raises(ValueError, match="NaN"):
        Camera.from_model("SIMPLE_PINHOLE", 640, 480, [float("nan"), 320.0, 240.0])
    with pytest.raises(ValueError, match="positive"):
        Camera.from_model("SIMPLE_PINHOLE", 0, 480, [500.0, 320.0, 240.0])
    with pytest.raises(ValueError, match=r"\(\.\.\., 10\)"):
        Camera(torch.zeros(4, 8))
    with pytest.raises(ValueError, match="unsupported camera model"):
        Camera(torch.zeros(10), model="EUCM")
    with pytest.raises(ValueError, match="unbatched"):
        Camera(torch.zeros(2, 10)).to_colmap()
    colmap = pycolmap.Camera(model="FOV", width=640, height=480, params=[500, 500, 320, 240, 0.9])
    with pytest.raises(ValueError, match="'FOV'"):
        Camera.from_colmap(colmap)


def test_from_K_keeps_our_convention_and_colmap_params_shift_back():
    K = torch.tensor([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    cam = Camera.from_K(K, 640, 480, (-0.1, 0.02, 1e-3, -2e-3), model="OPENCV")
    assert cam.c.tolist() == [319.5, 239.5] and cam.f.tolist() == [500.0, 480.0]
    model, w, h, params = cam.colmap_params()
    assert (model, w, h) == ("OPENCV", 640, 480)
    assert params == pytest.approx([500.0, 480.0, 320.0, 240.0, -0.1, 0.02, 1e-3, -2e-3])
    back = Camera.from_model(model, w, h, params)
    assert torch.allclose(back.data, cam.data)
    batched = Camera.from_K(K.expand(3, 3, 3), 640, 480)
    assert batched.shape == (3,) and torch.equal(batched.data[1], Camera.from_K(K, 640, 480).data)


def test_pixel_conventions_are_inverse():
    p2d = torch.tensor([[0.0, 0.0], [10.25, 3.5]])
    colmap = Camera.pixels_to_colmap(p2d)
    assert colmap.tolist() == [[0.5, 0.5], [10.75, 4.0]]  # the top-left pixel's centre
    assert torch.equal(Camera.pixels_from_colmap(colmap), p2d)
