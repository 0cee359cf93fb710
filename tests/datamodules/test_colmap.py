"""Pairs and retrieval tuples from any COLMAP model: a procedural export (always) and the
Middlebury temple ring triangulated from its ground-truth poses by benchmarks/bench_real.py's
own code (when ../shared/data is there); fine-tuning through configs/finetune_colmap.yaml."""

import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from dran_lightning.datamodules import ColmapPairsDataModule, ColmapRetrievalDataModule
from dran_lightning.datamodules.colmap import ColmapMap

from dran_lightning.commands.lightning import run_lightning_cli
from dran_lightning.geometry import Camera, Pose
from dran_lightning.io.checkpoint import DEFAULT_CHECKPOINT, load_dran
from dran_lightning.world import export_scene

from ..benchmark_scripts import load_benchmark
from .consistency import photometric_errors

REPO = Path(__file__).resolve().parents[2]
TEMPLE = REPO / ".." / "shared" / "data" / "middlebury_temple_ring"


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap_export")
    return export_scene(root, num_db=12, queries_per_condition=0, image_size=(160, 120))


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    """The first 12 temple images at their ground-truth poses, SIFT-triangulated (bench_real)."""
    if not (TEMPLE / "gt_cameras_colmap.txt").is_file():
        pytest.skip(f"real data not found: {TEMPLE}")
    bench_real = load_benchmark("bench_real")
    work = tmp_path_factory.mktemp("temple")
    rows = bench_real.read_gt(TEMPLE)[:12]
    bench_real.prepare(rows, work / "images", 640)
    bench_real.build_map(rows, rows, work)
    return work


def _model_points(sfm: Path, image_name: str) -> tuple[np.ndarray, np.ndarray]:
    """World points (K, 3) observed by an image and their keypoints (K, 2), COLMAP convention."""
    rec = pycolmap.Reconstruction(str(sfm))
    image = next(im for im in rec.images.values() if im.name == image_name)
    observed = [p for p in image.points2D if p.has_point3D()]
    xyz = np.array([rec.points3D[p.point3D_id].xyz for p in observed])
    return xyz, np.array([p.xy for p in observed])


def _check_pairs(sfm, images, resize, batches, max_reprojection_px, max_ratio):
    """Every pair shares points that both views observe; their projections land on the image,
    at the model's keypoints (resized), and on the same colours in both views."""
    colmap = ColmapMap(sfm, images, 30, 8, 8)
    ratios = []
    for batch in batches:
        for b in range(len(batch["scene"])):
            ref, query = batch["ref"], batch["query"]
            observed = ref["points3D_observed"][b]
            assert observed.sum() >= 30  # min_common shared points at least
            p3d = ref["points3D"][b].double()
            camera_ref, camera_q = (Camera(v["camera"][b].double()) for v in (ref, query))
            p_ref, valid_ref = camera_ref.project(p3d)
            q_from_ref = Pose.from_matrix(batch["T_r2q_gt"][b].double())
            _, valid_q = camera_q.project(q_from_ref.transform(p3d))
            assert (valid_ref & valid_q)[observed].all()  # uncropped: every shared point lands
            # the reference point projections are the model's keypoints of that image
            name = colmap.model.image_names[int(ref["index"][b])]
            xyz, keypoints = _model_points(Path(sfm), name)
            T = ref["T_w2cam"][b].double().numpy()
            in_ref = xyz @ T[:3, :3].T + T[:3, 3]
            chosen = p3d[observed].numpy()
            match = np.linalg.norm(chosen[:, None] - in_ref[None], axis=-1).argmin(1)
            s = resize / min(colmap.model.cameras[0][:2])
            expected = keypoints[match] * s - 0.5  # COLMAP (corner origin) -> ours, resized
            error = np.linalg.norm(p_ref[observed].numpy() - expected, axis=1)
            assert np.median(error) < max_reprojection_px, np.median(error)
            err, shuffled, _ = photometric_errors(batch, b)
            ratios.append(err / shuffled)
    assert np.mean(ratios) < max_ratio, ratios


def test_pairs_from_a_procedural_export(export):
    dm = ColmapPairsDataModule(
        sfm=str(export.sfm),
        images=str(export.images),
        resize=96,
        crop=None,
        max_num_points3D=64,
        num_workers=0,
        batch_size=3,
        train_pairs=20,
    )
    dm.setup("fit")
    batches = [b for _, b in zip(range(3), dm.train_dataloader())]
    assert batches[0]["query"]["image"].shape == (3, 3, 96, 128)
    assert batches[0]["ref"]["points3D"].shape == (3, 64, 3)
    # exact geometry: the model's corners are reprojections within 0.5 px of the truth
    _check_pairs(export.sfm, export.images, 96, batches, 0.35, 0.35)
    # every 8th image (name order) is held out: training never sees it, validation queries it
    colmap = ColmapMap(export.sfm, export.images, 30, 8, 8)
    held_out = set(np.flatnonzero(colmap.val).tolist())
    assert held_out == {4}  # db/0004.png: names sorted, 8 // 2 = 4, then every 8th
    for split, queries_held_out in (("train", False), ("val", True)):
        dataset = dm.datasets[split]
        for _, q, r, overlap in dataset.pairs_for_epoch(0):
            assert (q in held_out) == queries_held_out and r not in held_out
            assert 0.2 < overlap <= 1.0
    assert len(dm.datasets["train"]) == 20  # of the 70 or so covisible training pairs
    train_items = {(q, r) for _, q, r, _ in dm.datasets["train"].pairs_for_epoch(0)}
    assert train_items != {(q, r) for _, q, r, _ in dm.datasets["train"].pairs_for_epoch(1)}


def test_pairs_from_a_real_map(temple):
    dm = ColmapPairsDataModule(
        sfm=str(temple / "sfm"),
        images=str(temple / "images"),
        resize=240,
        crop=None,
        max_num_points3D=128,
        num_workers=0,
    )
    dm.setup("fit")
    batches = [b for _, b in zip(range(4), dm.train_dataloader())]
    # SIFT points triangulated at the ground-truth poses: keypoints within a pixel (at 640 px)
    _check_pairs(temple / "sfm", temple / "images", 240, batches, 0.5, 0.5)


def test_cropped_pairs_keep_the_points_inside_the_crop(export):
    dm = ColmapPairsDataModule(
        sfm=str(export.sfm),
        images=str(export.images),
        resize=96,
        crop=80,
        max_num_points3D=64,
        num_workers=0,
        batch_size=2,
    )
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["ref"]["image"].shape == (2, 3, 80, 80)
    for b in range(2):
        observed = batch["ref"]["points3D_observed"][b]
        p2d, valid = Camera(batch["ref"]["camera"][b]).project(batch["ref"]["points3D"][b])
        assert valid[observed].all() and (p2d[observed] <= 79.5).all()


def test_retrieval_tuples(export):
    dm = ColmapRetrievalDataModule(
        sfm=str(export.sfm),
        images=str(export.images),
        image_size=64,
        num_negatives=2,
        num_workers=0,
        batch_size=2,
    )
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (2, 4, 3, 64, 64)
    colmap = ColmapMap(export.sfm, export.images, 30, 8, 8)
    overlap = np.maximum(colmap.overlap, colmap.overlap.T)
    tuples = [dm.datasets[s][i] for s in ("train", "val") for i in range(6)]
    for t in tuples:
        q, p, *negatives = t["place"].tolist()
        # the positive carries the query's place; the negatives are their own images
        assert q == p and len(set(negatives)) == 2 and q not in negatives
        assert all(overlap[q, n] <= 0.02 for n in negatives)
    assert all(not colmap.val[t["place"][2:]].any() for t in tuples)
    assert {int(t["place"][0]) for t in tuples[6:]} == {4}  # validation queries: held out
    train = dm.datasets["train"]
    for q in train.queries:  # positives: images sharing over 30 % of the points of either
        assert len(train.positives[q]) and (overlap[q, train.positives[q]] > 0.3).all()
    torch.testing.assert_close(train[5]["images"], train[5]["images"])  # seeded per item
    assert not torch.equal(train[5]["images"], train[5 + len(train)]["images"])  # next epoch


def test_clear_errors(export, tmp_path):
    rec = pycolmap.Reconstruction(str(export.sfm))
    for frame_id in sorted(rec.reg_frame_ids())[2:]:
        rec.deregister_frame(frame_id)
    (tmp_path / "two").mkdir()
    rec.write(str(tmp_path / "two"))
    with pytest.raises(ValueError, match=r"has 2 registered image.*at least 3"):
        ColmapPairsDataModule(sfm=str(tmp_path / "two"), images=str(export.images)).setup("fit")
    with pytest.raises(ValueError, match="no covisible image pair"):
        ColmapPairsDataModule(
            sfm=str(export.sfm), images=str(export.images), min_common=10**6
        ).setup("fit")
    with pytest.raises(ValueError, match=r"no train pair .* overlap in \(0.99, 1.0\]"):
        ColmapPairsDataModule(
            sfm=str(export.sfm), images=str(export.images), min_overlap=0.99
        ).setup("fit")
    images = tmp_path / "images"
    shutil.copytree(export.images, images)
    (images / "db" / "0003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"absent from .*images: db/0003.png"):
        ColmapPairsDataModule(sfm=str(export.sfm), images=str(images)).setup("fit")
    with pytest.raises(FileNotFoundError, match="image folder of the COLMAP model not found"):
        ColmapPairsDataModule(sfm=str(export.sfm), images=str(tmp_path / "nowhere")).setup("fit")
    small = cv2.resize(cv2.imread(str(export.images / "db" / "0002.png")), (80, 60))
    cv2.imwrite(str(images / "db" / "0003.png"), small)
    dm = ColmapPairsDataModule(sfm=str(export.sfm), images=str(images), num_workers=0)
    dm.setup("fit")
    with pytest.raises(ValueError, match=r"0003.png is 80x60 but its camera .* is 160x120"):
        for i in range(len(dm.datasets["train"])):
            dm.datasets["train"][i]
    with pytest.raises(ValueError, match=r"no train image .* has a positive .* 11 negatives"):
        ColmapRetrievalDataModule(
            sfm=str(export.sfm), images=str(export.images), num_negatives=11
        ).setup("fit")


@pytest.mark.slow
@pytest.mark.parametrize("where", ["export", "temple"])
def test_finetune_config_fits_a_map(where, request, tmp_path):
    """`dran fit --config configs/finetune_colmap.yaml --data.init_args.sfm ... --images ...`
    starts from the embedded model and trains the localization branch only."""
    root = request.getfixturevalue(where)
    sfm, images = (root.sfm, root.images) if where == "export" else (root / "sfm", root / "images")
    torch.manual_seed(0)
    cli = run_lightning_cli(
        [
            "fit",
            "--config",
            str(REPO / "configs" / "finetune_colmap.yaml"),
            f"--data.init_args.sfm={sfm}",
            f"--data.init_args.images={images}",
            f"--model.init_args.init_from={DEFAULT_CHECKPOINT}",
            "--trainer.fast_dev_run=2",
            "--data.init_args.resize=96",
            "--data.init_args.crop=96",
            "--data.init_args.num_workers=0",
            "--data.init_args.max_num_points3D=64",
            "--model.init_args.network.num_iters=2",
            f"--trainer.default_root_dir={tmp_path}",
            f"--trainer.logger.init_args.save_dir={tmp_path}",
        ],
    )
    assert cli.trainer.state.finished and cli.trainer.global_step == 2
    assert torch.isfinite(cli.trainer.callback_metrics["train/loss"])
    start = load_dran(DEFAULT_CHECKPOINT).state_dict()
    trained = cli.model.model.state_dict()
    for key in ("extractor.encoder.0.0.weight", "extractor.embedding.pool.p"):
        torch.testing.assert_close(trained[key], start[key])  # frozen: retrieval unchanged
    moved = [k for k in start if k.startswith("extractor.decoder") and "weight" in k]
    assert any(not torch.equal(trained[k], start[k]) for k in moved)
