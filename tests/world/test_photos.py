"""Real photographs as textures of the procedural world, and the real-camera conditions."""

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from dran_lightning.datamodules import SyntheticPairsDataModule
from torch.utils.data import DataLoader

from dran_lightning.world import appearance, camera_pose, make_scene, pinhole_K
from dran_lightning.world import photos as photos_module
from dran_lightning.world.appearance import photographic
from dran_lightning.world.photos import (
    BENCHMARK_SETS,
    PhotoBank,
    PhotoLayer,
    assign_photos,
    mipmaps,
    photo_bank,
)
from dran_lightning.world.render import render, sensor
from dran_lightning.world.trajectory import path_frame

from ..benchmark_scripts import load_benchmark
from ..datamodules.consistency import photometric_errors

REPO = Path(__file__).resolve().parents[2]
STAGED = REPO.parent / "shared" / "data"  # the staged image sets, when this machine has them
SIZE = (96, 72)
needs_data = pytest.mark.skipif(not STAGED.is_dir(), reason=f"real data not found: {STAGED}")


def _bank(**kwargs) -> PhotoBank:
    """A bank; without photo_root (scikit-image's photos only) its warning is expected."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank = photo_bank(**kwargs)
    if not bank.num_tiles:
        pytest.skip("no photographs: neither ../shared/data nor scikit-image")
    return bank


def test_benchmark_sets_cover_what_bench_real_evaluates():
    bench_real = load_benchmark("bench_real")
    assert set(bench_real.SETS.values()) <= BENCHMARK_SETS


@needs_data
def test_bank_holds_the_staged_photos_except_the_benchmark_sets():
    bank = _bank(photo_root=str(STAGED))
    assert photo_bank(photo_root=str(STAGED)) is bank  # built once per process
    sets = {name.split("/")[0] for name in bank.names if not name.startswith("skimage:")}
    assert {"sacre_coeur", "scannet_pairs"} <= sets and not sets & BENCHMARK_SETS
    held_out = {p.name for s in BENCHMARK_SETS for p in (STAGED / s).rglob("*")}
    assert not {name.split("/")[-1] for name in bank.names} & held_out
    levels = bank.levels
    assert levels[0].shape[1:] == (256, 256, 3) and levels[-1].shape[1:] == (1, 1, 3)
    assert len(levels) == 9 and all(level.dtype == np.uint8 for level in levels)
    means = levels[0].reshape(bank.num_tiles, -1).mean(1) / 255
    assert means.min() > 0.2 and means.max() < 0.66  # brightness-normalised (highlights clip)


def test_a_photo_root_that_is_not_a_folder_is_an_error(tmp_path):
    with pytest.raises(ValueError, match=r"photo_root '.*absent' is not a folder; expected one"):
        photo_bank.__wrapped__(str(tmp_path / "absent"), 64)


def test_without_photo_root_the_bank_falls_back_with_a_warning(monkeypatch):
    pytest.importorskip("skimage")
    with pytest.warns(UserWarning, match="no photo_root given .*; using the scikit-image"):
        bank = photo_bank.__wrapped__(None, 64)
    assert bank.num_tiles >= len(photos_module.SKIMAGE_PHOTOS)
    assert all(name.startswith("skimage:") for name in bank.names)
    monkeypatch.setattr(photos_module, "_skimage_photos", list)
    with pytest.warns(UserWarning, match="scenes keep procedural textures"):
        empty = photo_bank.__wrapped__(None, 64)
    assert empty.num_tiles == 0
    # the world still renders: every surface keeps its procedural texture
    scene = make_scene("street", 2)
    T = camera_pose([8.0, 0.0, 1.6], 30.0)
    K = pinhole_K(*SIZE)
    plain = render(scene, T, K, SIZE, "day", seed=1)
    fallback = render(assign_photos(scene, empty, 1.0), T, K, SIZE, "day", seed=1)
    np.testing.assert_array_equal(plain.image, fallback.image)


def test_mipmaps_and_trilinear_sampling():
    rng = np.random.default_rng(0)
    tiles = rng.integers(0, 256, (3, 16, 16, 3)).astype(np.uint8)
    levels = mipmaps(tiles)
    assert [level.shape[1] for level in levels] == [16, 8, 4, 2, 1]
    box = tiles.astype(np.float64).reshape(3, 8, 2, 8, 2, 3).mean((2, 4))
    np.testing.assert_array_equal(levels[1], np.round(box).astype(np.uint8))
    bank = PhotoBank(levels, ("a", "b", "c"))
    t, row, col = np.meshgrid(np.arange(3), np.arange(16), np.arange(16), indexing="ij")
    t, row, col = t.ravel(), row.ravel(), col.ravel()
    exact = bank.sample(t, col + 0.5, row + 0.5, np.full(t.shape, 0.7))  # below 1 texel: level 0
    np.testing.assert_allclose(exact, tiles[t, row, col] / 255, atol=1e-6)
    # 4 texels per pixel: level 2, at the centres of its texels
    t2, r2, c2 = t[::4], row[::4] // 4, col[::4] // 4
    coarse = bank.sample(t2, 4 * c2 + 2.0, 4 * r2 + 2.0, np.full(t2.shape, 4.0))
    np.testing.assert_allclose(coarse, levels[2][t2, r2, c2] / 255, atol=1e-6)
    # between two levels: the blend of both
    between = bank.sample(t2, 4 * c2 + 2.0, 4 * r2 + 2.0, np.full(t2.shape, 2 * np.sqrt(2)))
    level1 = bank.sample(t2, 4 * c2 + 2.0, 4 * r2 + 2.0, np.full(t2.shape, 2.0))
    np.testing.assert_allclose(between, 0.5 * (level1 + coarse), atol=1e-5)
    # half-way between two texel centres: their mean (bilinear), clamped at the tile edge
    mid = bank.sample(np.zeros(2, int), np.array([1.0, 0.0]), np.array([0.5, 0.5]), np.ones(2))
    np.testing.assert_allclose(mid[0], tiles[0, 0, :2].mean(0) / 255, atol=1e-6)
    np.testing.assert_allclose(mid[1], tiles[0, 0, 0] / 255, atol=1e-6)


def test_photos_stand_upright_one_tile_per_square():
    half = np.zeros((1, 16, 16, 3), np.uint8)
    half[:, :8] = 255  # the upper half of the photo is white
    upright = PhotoLayer(
        PhotoBank(mipmaps(half), ("h",)), np.array([5]), np.array([0.01]), np.array([[0.0, 16.0]])
    )
    b = np.array([0.02, 0.14])  # 2 and 14 texels above the bottom of the first square
    colours = upright.sample(np.zeros(2, int), np.full(2, 0.05), b, np.full(2, 0.005))
    np.testing.assert_allclose(colours[:, 0], [0.0, 1.0])
    # many constant tiles: one tile per 16-texel square, chosen by the square and the seed
    flat = np.repeat(np.arange(40, dtype=np.uint8), 16 * 16 * 3).reshape(40, 16, 16, 3)
    layer = PhotoLayer(
        PhotoBank(mipmaps(flat), tuple("t" * 40)),
        np.array([7]),
        np.array([1 / 16]),
        np.zeros((1, 2)),
    )
    a, b = (g.ravel() for g in np.meshgrid(np.arange(0.05, 6, 0.1), np.arange(0.05, 6, 0.1)))
    tile = np.round(layer.sample(np.zeros(len(a), int), a, b, np.full(len(a), 1e-3))[:, 0] * 255)
    squares = np.floor(a) * 100 + np.ceil(b)
    for square in np.unique(squares):
        assert len(np.unique(tile[squares == square])) == 1
    assert len(np.unique(tile)) > 15


def _views(scene, look):
    K = pinhole_K(*SIZE)
    point, heading = path_frame(scene, 6.0)
    T_a = camera_pose(point, heading + 40.0)
    T_b = camera_pose(point + np.array([0.3, 0.2, 0.05]), heading + 44.0, 2.0)
    return [render(scene, T, K, SIZE, look, seed=0) for T in (T_a, T_b)]


def test_photo_world_keeps_the_geometry_and_is_consistent_across_views():
    scene = make_scene("street", 1)
    textured = assign_photos(scene, _bank(), fraction=1.0)
    assert (textured.photos.seed >= 0).all() and textured.photos.scale.min() >= 0.01
    assert photos_module.assign_photos(scene, _bank(), 1.0).photos.seed.tolist() == (
        textured.photos.seed.tolist()
    )  # the same scene gives the same textures
    look = replace(appearance("overcast"), noise_std=0.0)
    plain_a, _ = _views(scene, look)
    view_a, view_b = _views(textured, look)
    np.testing.assert_array_equal(view_a.depth, plain_a.depth)
    np.testing.assert_array_equal(view_a.surface, plain_a.surface)
    surface = view_a.surface >= 0
    assert np.abs(view_a.image - plain_a.image)[surface].mean() > 0.05
    # a point seen in both views has the same colour there
    ys, xs = np.nonzero(surface)
    z = view_a.depth[ys, xs]
    K, T_a, T_b = view_a.K, view_a.cam_from_world, view_b.cam_from_world
    p = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], 1)
    q = p @ (T_b @ np.linalg.inv(T_a))[:3, :3].T + (T_b @ np.linalg.inv(T_a))[:3, 3]
    uv = np.round(q[:, :2] / q[:, 2:] @ K[:2, :2].T + K[:2, 2]).astype(int)
    ok = (uv >= 0).all(1) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] < SIZE[1])
    ok[ok] &= np.abs(view_b.depth[uv[ok, 1], uv[ok, 0]] - q[ok, 2]) < 0.02 * q[ok, 2]
    assert ok.mean() > 0.5
    col_a, col_b = view_a.image[ys[ok], xs[ok]], view_b.image[uv[ok, 1], uv[ok, 0]]
    err = np.abs(col_a - col_b).mean()
    shuffled = np.abs(col_a - np.random.default_rng(0).permutation(col_b)).mean()
    assert err < 0.4 * shuffled, (err, shuffled)


def test_photo_facades_keep_their_windows_by_day_and_night():
    plain = make_scene("street", 1)
    scene = assign_photos(plain, _bank(), fraction=1.0)
    day, night = (_views(scene, look)[0].image.mean() for look in ("day", "night"))
    plain_day, plain_night = (_views(plain, look)[0].image.mean() for look in ("day", "night"))
    # this view looks at lit windows and a lamp: darker, about as much as the procedural street
    assert night < 0.9 * day and abs(night / day - plain_night / plain_day) < 0.15
    # the pixels that emit light at night (lit windows, signs) ...
    glow = replace(appearance("night"), ambient=0.0, sun=0.0, lamps=0.0, noise_std=0.0,
                   shot_noise=0.0, blur_sigma=0.0)  # fmt: skip
    view = _views(scene, glow)[0]
    lit = (view.surface >= 0) & (view.image.max(axis=-1) > 0.05)
    assert lit.sum() > 50
    # ... show the same procedural window or sign by day on the photo facade as on the plain one
    clean = replace(appearance("day"), noise_std=0.0)
    photo_day, plain_day = _views(scene, clean)[0].image, _views(plain, clean)[0].image
    np.testing.assert_allclose(photo_day[lit], plain_day[lit], atol=1e-5)
    walls = (view.surface >= 0) & ~lit
    assert np.abs(photo_day - plain_day)[walls].mean() > 0.05  # the walls between are photos


def test_photographic_conditions():
    rng = lambda: np.random.default_rng(3)  # noqa: E731
    look = photographic(appearance("day"), rng())
    assert look == photographic(appearance("day"), rng())
    looks = [photographic(appearance("night"), np.random.default_rng(i)) for i in range(200)]
    exposure = np.array([x.exposure for x in looks])
    assert 0.5 <= exposure.min() < 0.7 and 1.4 < exposure.max() <= 2.0
    assert all(x.shot_noise > appearance("night").shot_noise for x in looks)
    assert all(x.blur_sigma >= appearance("night").blur_sigma for x in looks)
    quality = np.array([x.jpeg_quality for x in looks])
    assert (
        0.7 < (quality > 0).mean() < 0.9
        and quality.max() <= 95
        and quality[quality > 0].min() >= 35
    )
    red_blue = np.array([x.tint[0] / x.tint[2] for x in looks]) / (1.0 / 0.8)
    assert red_blue.min() < 0.8 and red_blue.max() > 1.2  # white balance off both ways
    flat = np.full((48, 64, 3), 0.5, np.float32)
    clean = replace(appearance("day"), noise_std=0.0)
    vignetted = sensor(flat.copy(), replace(clean, vignetting=0.3))
    assert vignetted[24, 32, 0] == pytest.approx(0.5, abs=2e-3)
    assert vignetted[0, 0, 0] == pytest.approx(0.35, abs=1e-6)
    scene = make_scene("street", 1)
    image = _views(scene, clean)[0].image
    jpeg = sensor(image.copy(), replace(clean, jpeg_quality=30))
    diff = np.abs(jpeg - image)
    assert 0.004 < diff.mean() < 0.05 and abs(jpeg.mean() - image.mean()) < 0.01


def test_photo_datamodule_is_reproducible_in_workers_and_consistent():
    args = dict(image_size=(64, 64), train_pairs=3, val_pairs=2, max_num_points3D=64, num_scenes=3)
    dm = SyntheticPairsDataModule(batch_size=3, textures="photos", camera_effects=True, **args)
    dm.setup("fit")
    again = SyntheticPairsDataModule(batch_size=3, textures="photos", camera_effects=True, **args)
    again.setup("fit")
    np.testing.assert_array_equal(
        dm.datasets["train"][1]["query"]["image"], again.datasets["train"][1]["query"]["image"]
    )
    plain = SyntheticPairsDataModule(batch_size=3, **args)
    plain.setup("fit")
    ours, theirs = dm.datasets["train"][1], plain.datasets["train"][1]
    np.testing.assert_array_equal(ours["T_r2q_gt"], theirs["T_r2q_gt"])  # same geometry
    assert (ours["ref"]["image"] - theirs["ref"]["image"]).abs().mean() > 0.01
    # a DataLoader worker builds its own bank and renders the same images
    worker = next(iter(DataLoader(dm.datasets["train"], batch_size=3, num_workers=1)))
    main = next(iter(DataLoader(dm.datasets["train"], batch_size=3, num_workers=0)))
    np.testing.assert_array_equal(worker["query"]["image"], main["query"]["image"])
    # without the camera effects, the reference points land on the same colours
    clean = SyntheticPairsDataModule(
        batch_size=3,
        textures="photos",
        conditions=("overcast",),
        reference_conditions=("overcast",),
        jitter=False,
        **args,
    )
    clean.setup("fit")
    batch = next(iter(clean.train_dataloader()))
    for b in range(3):
        err, shuffled, n = photometric_errors(batch, b)
        assert n > 10 and err < 0.35 * shuffled, (b, err, shuffled, n)
    with pytest.raises(ValueError, match="textures must be"):
        SyntheticPairsDataModule(textures="paint", **args).setup("fit")
