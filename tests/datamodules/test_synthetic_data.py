import numpy as np
import pytest
import torch
from dran_lightning.datamodules import SyntheticPairsDataModule, SyntheticRetrievalDataModule
from dran_lightning.datamodules.sampling import EpochSampler
from torch.utils.data import DataLoader

from dran_lightning.geometry import Camera
from dran_lightning.world import make_scene, raycast

from .consistency import photometric_errors

SMALL = dict(image_size=(64, 64), train_pairs=6, val_pairs=3, max_num_points3D=64, num_scenes=3)


@pytest.fixture(scope="module")
def pairs():
    dm = SyntheticPairsDataModule(
        batch_size=3,
        conditions=("overcast",),
        reference_conditions=("overcast",),
        jitter=False,
        **SMALL,
    )
    dm.setup("fit")
    return dm


def test_pair_batch_layout(pairs):
    batch = next(iter(pairs.train_dataloader()))
    assert batch["query"]["image"].shape == (3, 3, 64, 64)
    assert batch["ref"]["camera"].shape == (3, 10) and batch["ref"]["T_w2cam"].shape == (3, 4, 4)
    assert batch["ref"]["points3D"].shape == (3, 64, 3) and batch["ref"]["points3D_observed"].all()
    assert batch["T_r2q_gt"].shape == batch["T_r2q_init"].shape == (3, 4, 4)
    assert ((batch["overlap"] > 0.3) & (batch["overlap"] <= 1.0)).all()
    assert len(batch["scene"]) == 3 and batch["scene"][0].startswith("street-")


def test_pairs_are_geometrically_consistent(pairs):
    batch = next(iter(pairs.train_dataloader()))
    for b in range(3):
        err, shuffled, n = photometric_errors(batch, b)
        assert n > 10 and err < 0.3 * shuffled, (b, err, shuffled, n)
        # the points lie on the rendered surfaces of the reference view
        kind, seed = batch["scene"][b].split("-")
        camera = Camera(batch["ref"]["camera"][b].double())
        p2d, valid = camera.project(batch["ref"]["points3D"][b].double())
        K = np.array([[camera.f[0], 0, camera.c[0]], [0, camera.f[1], camera.c[1]], [0, 0, 1]])
        depth = raycast(
            make_scene(kind, int(seed)), batch["ref"]["T_w2cam"][b].double().numpy(), K, (64, 64)
        ).depth
        xy = p2d[valid].round().long().numpy()
        z = batch["ref"]["points3D"][b][valid][:, 2].numpy()
        np.testing.assert_allclose(depth[xy[:, 1], xy[:, 0]], z, rtol=1e-3)


def test_initial_pose_is_between_reference_and_truth(pairs):
    sample = pairs.datasets["train"][0]
    gt, init = sample["T_r2q_gt"].double(), sample["T_r2q_init"].double()
    ratio = init[:3, 3].norm() / gt[:3, 3].norm()
    assert 0.75 - 1e-5 <= ratio <= 1.0 + 1e-5


def test_determinism_across_workers_and_epochs(pairs):
    dataset = pairs.datasets["train"]
    loader = DataLoader(dataset, batch_size=2, num_workers=2, sampler=EpochSampler(6, True, 0))
    with_workers = [b["query"]["image"] for b in loader]
    in_process = [
        b["query"]["image"]
        for b in DataLoader(dataset, batch_size=2, sampler=EpochSampler(6, True, 0))
    ]
    for a, b in zip(with_workers, in_process):
        torch.testing.assert_close(a, b)
    # another epoch draws new pairs; the validation split uses other scenes
    assert not torch.equal(dataset[6]["query"]["image"], dataset[0]["query"]["image"])
    val_scenes = {pairs.datasets["val"][i]["scene"] for i in range(3)}
    train_scenes = {dataset[i]["scene"] for i in range(6)}
    assert not val_scenes & train_scenes


def test_retrieval_tuples():
    dm = SyntheticRetrievalDataModule(
        batch_size=2,
        image_size=(48, 48),
        train_tuples=2,
        val_tuples=2,
        num_negatives=3,
        num_scenes=3,
    )
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (2, 5, 3, 48, 48) and batch["place"].shape == (2, 5)
    place = batch["place"]
    assert (place[:, 0] == place[:, 1]).all()
    assert (place[:, 2:] != place[:, :1]).all()
    again = next(iter(dm.train_dataloader()))
    torch.testing.assert_close(batch["images"], again["images"])


def test_retrieval_positives_overlap_and_negatives_do_not():
    from dran_lightning.datamodules.synthetic.datasets import SyntheticTuples, WorldConfig, overlap

    dataset = SyntheticTuples(WorldConfig(image_size=(48, 48), num_scenes=2), 6, num_negatives=4)
    same_scene_negatives = 0
    for index in range(6):
        views, places, _ = dataset.views(index)
        (scene, T_q, _), (_, T_pos, _) = views[:2]
        query = dataset._geometry(scene, T_q)
        assert overlap(query, dataset._geometry(scene, T_pos)) > 0.3
        for (scene_neg, T_neg, _), place in zip(views[2:], places[2:]):
            assert place != places[0]
            if scene_neg is scene:
                same_scene_negatives += 1
                negative = dataset._geometry(scene, T_neg)
                assert max(overlap(query, negative), overlap(negative, query)) <= 0.05
    assert same_scene_negatives > 0


def test_bad_arguments():
    dm = SyntheticPairsDataModule(min_overlap=0.9, max_overlap=0.5)
    with pytest.raises(ValueError, match="min_overlap"):
        dm.setup("fit")
    with pytest.raises(ValueError, match="appearance condition"):
        SyntheticPairsDataModule(conditions=("nope",)).setup("fit")
    with pytest.raises(RuntimeError, match="setup"):
        SyntheticPairsDataModule().train_dataloader()


def test_augmentation_hook_changes_training_queries_only():
    from types import SimpleNamespace

    dm = SyntheticPairsDataModule(batch_size=2, augment=True, **SMALL)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    query, ref = batch["query"]["image"].clone(), batch["ref"]["image"].clone()
    dm.trainer = SimpleNamespace(training=False)
    out = dm.on_after_batch_transfer(batch, 0)
    torch.testing.assert_close(out["query"]["image"], query)
    dm.trainer = SimpleNamespace(training=True)
    torch.manual_seed(0)
    out = dm.on_after_batch_transfer(batch, 0)
    assert (out["query"]["image"] - query).abs().mean() > 1e-3
    torch.testing.assert_close(out["ref"]["image"], ref)
    assert 0 <= out["query"]["image"].min() and out["query"]["image"].max() <= 1
