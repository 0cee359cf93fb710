import numpy as np
import pytest
import torch
from dran_lightning.datamodules import CMUDataModule, preprocess_cmu
from dran_lightning.datamodules.cmu import read_query_poses, sensor_camera
from dran_lightning.datamodules.scene_info import load_scene_info

from .consistency import photometric_errors
from .fixtures import write_cmu_slice


@pytest.fixture(scope="module")
def cmu(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmu")
    write_cmu_slice(root, 8)
    write_cmu_slice(root, 6, num_db=4, num_queries=2)
    preprocess_cmu(root, slices=(8, 6), min_common=20)
    return root


def _module(root, **kwargs):
    args = dict(
        root=str(root),
        train_slices=(8,),
        val_slices=(6,),
        batch_size=2,
        num_workers=2,
        resize=96,
        crop=96,
        max_num_points3D=48,
        min_overlap=0.1,
    )
    return CMUDataModule(**(args | kwargs))


def test_preprocessing(cmu):
    info = load_scene_info(cmu / "scene_info" / "slice8.npz")
    assert len(info["ref_image_names"]) == 5 and len(info["query_image_names"]) == 3
    q, r = info["query_to_ref_distance_matrix"].shape
    assert (q, r) == (3, 5) and info["query_overlap_matrix"].shape == (3, 5)
    closest = info["query_closest_indices"]
    d = info["query_to_ref_distance_matrix"]
    assert (d[np.arange(3), closest] <= d.min(1) + 1e-9).all()  # all db views are within 30 deg
    np.testing.assert_array_equal(
        info["query_overlap_matrix"][0], info["ref_overlap_matrix"][closest[0]]
    )
    # t = -R c: the stored query pose maps the camera centre of the file to the origin
    poses = read_query_poses(cmu / "slice8" / "camera-poses")
    R, t = poses[str(info["query_image_names"][0])]
    np.testing.assert_allclose(info["query_poses"][1][0], t)
    np.testing.assert_allclose(-R.T @ t, [3.3, 0.4, 1.7], atol=1e-9)  # the fixture's first query


def test_pairs_through_the_datamodule_are_consistent(cmu):
    dm = _module(cmu)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    batch = batches[0]
    assert batch["query"]["image"].shape == (2, 3, 96, 96)
    assert batch["query"]["camera"][0, 0:2].tolist() == [96.0, 96.0]
    torch.testing.assert_close(batch["T_r2q_init"], torch.eye(4).expand(2, 4, 4))
    ratios = []
    for batch in batches:
        assert (torch.linalg.norm(batch["T_r2q_gt"][:, :3, 3], dim=1) < 7.0).all()
        for b in range(len(batch["scene"])):
            err, shuffled, n = photometric_errors(batch, b)
            if n >= 8:
                assert err < 0.65 * shuffled, (err, shuffled, n)
                ratios.append(err / shuffled)
    # the images went through OPENCV distortion, 8x upsampling, resize and crop
    assert len(ratios) >= 3 and np.mean(ratios) < 0.35
    assert set(next(iter(dm.val_dataloader()))["scene"]) == {"slice6"}


def test_sensor_cameras():
    c0 = sensor_camera("img_00001_c0_123us.jpg")
    assert c0.model == "OPENCV" and c0.size.tolist() == [1024.0, 768.0]
    assert abs(c0.c[0].item() - (525.942323 - 0.5)) < 1e-9
    with pytest.raises(ValueError, match="c0\\|c1"):
        sensor_camera("frame_12.jpg")


def test_missing_data_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="CMU root"):
        _module(tmp_path / "nowhere").setup("fit")
    (tmp_path / "scene_info").mkdir()
    with pytest.raises(FileNotFoundError, match="slice8"):
        _module(tmp_path).setup("fit")
    (tmp_path / "slice8").mkdir()
    with pytest.raises(FileNotFoundError, match=r"slice8\.npz"):
        _module(tmp_path).setup("fit")
