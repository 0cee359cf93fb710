import warnings

import cv2
import numpy as np
import pytest
import pytorch_lightning as pl
import torch
from dran_lightning.datamodules.base import EpochDataModule
from dran_lightning.datamodules.sampling import (
    EpochSampler,
    ResumableDataLoader,
    initial_pose,
    pair_sample,
    photometric_augmentation,
    prepare_view,
    resize_scale,
    sample_points3D,
)
from pytorch_lightning.callbacks import ModelCheckpoint
from torch.utils.data import Dataset, SequentialSampler

from dran_lightning.geometry import Camera

from ..lit.stub_data import quiet_trainer


def _camera(w=40, h=30, f=35.0):
    return Camera.from_model("PINHOLE", w, h, [f, f, w / 2, h / 2])


def _pose(rvec, t):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = t
    return T


def test_resize_scale_rules():
    assert resize_scale(40, 30, 15, "min") == 0.5
    assert resize_scale(40, 30, 20, "max") == 0.5
    assert resize_scale(40, 30, 20, "min_if") == 1.0 and resize_scale(40, 30, 60, "min_if") == 2.0
    assert resize_scale(40, 30, None, "min") == 1.0
    with pytest.raises(ValueError, match="resize_by"):
        resize_scale(40, 30, 10, "mean")


def test_prepare_view_resize_and_crop_keep_the_camera_consistent():
    """A pixel's content and its camera ray stay together through resize and crop."""
    h, w = 30, 40
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    image = np.stack([xs / w, ys / h, np.zeros_like(xs)], -1)  # colour encodes the position
    camera = _camera()
    view = prepare_view(image, camera, np.eye(4), resize=45, crop=32, rng=np.random.default_rng(0))
    assert view.image.shape == (32, 32, 3)
    s = 45 / 30
    np.testing.assert_allclose(view.camera.f.numpy(), [35.0 * s, 35.0 * s])
    assert view.camera.size.tolist() == [32.0, 32.0]
    # a 3D point seen at original pixel (u, v) projects where the crop shows colour (u/w, v/h)
    u, v = 25.0, 12.0
    ray = np.array([(u - camera.c[0].item()) / 35.0, (v - camera.c[1].item()) / 35.0, 1.0])
    p2d, valid = view.camera.project(torch.tensor(ray[None] * 3.0))
    x, y = p2d[0].numpy()
    assert valid.item()
    colour = view.image[round(y), round(x)]
    np.testing.assert_allclose(colour[:2], [u / w, v / h], atol=0.6 / h)
    # without rng the crop is at (0, 0); smaller images are zero-padded
    fixed = prepare_view(image, camera, np.eye(4), resize=None, crop=35)
    np.testing.assert_array_equal(fixed.image[:30, :35], image[:, :35])
    assert (fixed.image[30:] == 0).all()


def test_sample_points3D_subsampling_and_forcing():
    rng = np.random.default_rng(0)
    ref = prepare_view(np.zeros((30, 40, 3), np.float32), _camera(), np.eye(4), None, None)
    in_view = np.stack([rng.uniform(-1, 1, 50), rng.uniform(-0.8, 0.8, 50), np.full(50, 4.0)], 1)
    behind = in_view * [1, 1, -1]
    world = np.concatenate([in_view, behind])  # points 50..99 are behind the camera
    observed = np.arange(100)  # observed, but only the first 50 project validly
    points, flags = sample_points3D(world, observed, ref, 20, True, rng)
    assert points.shape == (20, 3) and flags.all() and (points[:, 2] > 0).all()
    points, flags = sample_points3D(world, np.arange(10), ref, 30, True, rng)
    assert flags[:10].all() and not flags[10:].any()
    np.testing.assert_allclose(points[:10], world[:10], atol=1e-6)
    assert not np.isin(points[10:, 0], world[:10, 0]).any()  # forced points are unobserved ones
    points, flags = sample_points3D(world, np.arange(10), ref, 30, False, rng)
    assert flags.all() and np.isin(points[:, 0], world[:10, 0].astype(np.float32)).all()


def test_initial_pose_lies_on_the_path_to_the_identity():
    rng = np.random.default_rng(0)
    gt = _pose([0.1, -0.2, 0.05], [0.3, -0.1, 0.5])
    angle_gt = np.linalg.norm(cv2.Rodrigues(gt[:3, :3])[0])
    for _ in range(20):
        init = initial_pose(gt, (0.75, 1.0), rng)
        a = np.linalg.norm(init[:3, 3]) / np.linalg.norm(gt[:3, 3])
        assert 0.75 <= a <= 1.0
        np.testing.assert_allclose(np.linalg.norm(cv2.Rodrigues(init[:3, :3])[0]), a * angle_gt)
        np.testing.assert_allclose(init[:3, 3], a * gt[:3, 3])
    np.testing.assert_allclose(initial_pose(gt, (1.0, 1.0), rng), gt, atol=1e-12)
    np.testing.assert_array_equal(initial_pose(gt, None, rng), np.eye(4))


def test_pair_sample_relative_pose():
    ref = prepare_view(
        np.zeros((8, 8, 3), np.float32),
        _camera(8, 8, 8.0),
        _pose([0, 0.1, 0], [1, 0, 0]),
        None,
        None,
    )
    query = prepare_view(
        np.zeros((8, 8, 3), np.float32),
        _camera(8, 8, 8.0),
        _pose([0.05, 0, 0], [0, 1, 0]),
        None,
        None,
    )
    sample = pair_sample(query, ref, np.ones((4, 3)), np.ones(4, bool), np.eye(4), 0.5, "s")
    x_world = np.array([0.3, -0.2, 5.0, 1.0])
    x_ref = ref.cam_from_world @ x_world
    np.testing.assert_allclose(
        sample["T_r2q_gt"].double().numpy() @ x_ref, query.cam_from_world @ x_world, atol=1e-5
    )
    assert sample["ref"]["image"].shape == (3, 8, 8) and sample["query"]["camera"].shape == (10,)


def test_epoch_sampler_is_seeded_per_epoch():
    a, b = EpochSampler(10, True, seed=3), EpochSampler(10, True, seed=3)
    first = list(a)
    assert first == list(b) and sorted(first) == list(range(10))
    a.set_epoch(2)
    second = list(a)
    assert sorted(second) == list(range(20, 30)) and [x - 20 for x in second] != first
    assert list(EpochSampler(4, False, seed=0)) == [0, 1, 2, 3]


def test_epoch_sampler_skips_only_in_the_next_iteration():
    sampler = EpochSampler(10, True, seed=3)
    full = list(sampler)
    sampler.skip = 4
    assert list(sampler) == full[4:] and list(sampler) == full
    sampler.skip = 4
    sampler.set_epoch(0)  # the same epoch keeps the skip, another drops it
    assert list(sampler) == full[4:]
    sampler.skip = 4
    sampler.set_epoch(1)
    assert len(list(sampler)) == 10


def _indices(loader) -> list[list[int]]:
    return [batch.tolist() for batch in loader]


@pytest.mark.parametrize("drop_last", [False, True])
def test_resumable_loader_continues_the_epoch(drop_last):
    def loader():
        return ResumableDataLoader(
            range(100), batch_size=2, sampler=EpochSampler(11, True, seed=0), drop_last=drop_last
        )

    reference = loader()
    reference.sampler.set_epoch(1)
    epoch1 = _indices(reference)
    reference.sampler.set_epoch(2)
    epoch2 = _indices(reference)
    assert len(epoch1) == (5 if drop_last else 6)

    interrupted = loader()
    interrupted.sampler.set_epoch(1)
    iterator = iter(interrupted)
    head = [next(iterator).tolist() for _ in range(3)]
    state = interrupted.state_dict()
    assert head == epoch1[:3] and state == {"epoch": 1, "batches": 3}

    resumed = loader()
    resumed.load_state_dict(state)
    resumed.sampler.set_epoch(1)  # Lightning sets the epoch after loading the state
    iterator = iter(resumed)
    assert next(iterator).tolist() == epoch1[3]
    assert resumed.state_dict() == {"epoch": 1, "batches": 4}  # counts the skipped batches too
    assert [b.tolist() for b in iterator] == epoch1[4:]
    resumed.sampler.set_epoch(2)
    assert _indices(resumed) == epoch2


def test_resumable_loader_after_a_finished_epoch_starts_the_next():
    loader = ResumableDataLoader(range(100), batch_size=3, sampler=EpochSampler(10, True, seed=0))
    epoch0 = _indices(loader)
    state = loader.state_dict()
    assert state == {"epoch": 0, "batches": 4}
    loader.sampler.set_epoch(1)
    epoch1 = _indices(loader)
    resumed = ResumableDataLoader(range(100), batch_size=3, sampler=EpochSampler(10, True, seed=0))
    resumed.load_state_dict(state)
    assert resumed.state_dict() == {"epoch": 1, "batches": 0}
    assert _indices(resumed) == epoch1 != epoch0
    other = ResumableDataLoader(range(4), batch_size=2, sampler=SequentialSampler(range(4)))
    with pytest.warns(UserWarning, match="restarts from its first batch"):
        other.load_state_dict({"epoch": 0, "batches": 1})
    assert _indices(other) == [[0, 1], [2, 3]]


class _Indices(Dataset):
    def __len__(self) -> int:
        return 10

    def __getitem__(self, index: int) -> dict:
        return {"index": torch.tensor(index)}


class _IndexDataModule(EpochDataModule):
    """10 training items in batches of 3: 4 batches per epoch, the last one partial."""

    def __init__(self, num_workers: int):
        super().__init__(3, num_workers, augment=False, augment_strength=1.0, seed=0)

    def setup(self, stage: str | None = None) -> None:
        self.datasets = {"train": _Indices(), "val": _Indices()}


class _IndexRecorder(pl.LightningModule):
    """Records the item indices of its training batches; one weight, trained on them."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(()))
        self.seen: list[list[int]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append(batch["index"].tolist())
        return (self.weight - batch["index"].float()).square().mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=1e-3)


@pytest.mark.parametrize("num_workers", [0, 1])
def test_fit_resumed_mid_epoch_sees_the_batches_of_an_uninterrupted_run(tmp_path, num_workers):
    def fit(root, ckpt_path=None):
        module = _IndexRecorder()
        checkpoint = ModelCheckpoint(
            dirpath=root, filename="{step}", every_n_train_steps=2, save_top_k=-1
        )
        trainer = quiet_trainer(
            root,
            max_steps=10,
            callbacks=[checkpoint],
            enable_checkpointing=True,
            limit_val_batches=0,
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trainer.fit(module, _IndexDataModule(num_workers), ckpt_path=ckpt_path)
        assert not [w for w in caught if "not resumable" in str(w.message)]
        return module

    def loader_state(path):
        return torch.load(path, weights_only=True)["loops"]["fit_loop"]["state_dict"]

    full = fit(tmp_path / "full")
    assert len(full.seen) == 10 and sorted(i for b in full.seen[:4] for i in b) == list(range(10))
    # steps 2 and 6: in the middle of epochs 0 and 1; step 4: after the last batch of epoch 0
    for step in (2, 4, 6):
        ckpt = tmp_path / "full" / f"step={step}.ckpt"
        resumed = fit(tmp_path / f"resumed{step}", ckpt_path=ckpt)
        assert resumed.seen == full.seen[step:], step
        torch.testing.assert_close(resumed.weight, full.weight)
        saved = tmp_path / f"resumed{step}" / "step=8.ckpt"
        assert loader_state(saved) == loader_state(tmp_path / "full" / "step=8.ckpt")


def test_photometric_augmentation_stays_in_range():
    torch.manual_seed(0)
    x = torch.rand(4, 3, 24, 24)
    y = photometric_augmentation()(x)
    assert y.shape == x.shape and 0 <= y.min() and y.max() <= 1
    assert (y - x).abs().mean() > 1e-3
