import os

import numpy as np
import pytest
import torch

import dran_lightning.localization.database as database_module
from dran_lightning.io.database_file import DatabaseFile, read_fingerprint
from dran_lightning.localization import DatabaseOptions, MapDatabase
from tests.localization.helpers import TextureNet, smooth_texture


def test_build_contents_and_cache_reuse(tmp_path, small_map):
    sfm, images, model = small_map
    path = tmp_path / "db.h5"
    db = MapDatabase.build(path, sfm, images, TextureNet(), DatabaseOptions(pad=2), progress=False)
    assert db.names == model.image_names and len(db) == 4
    assert db.global_descriptors.shape == (4, 48)
    for i in range(4):
        kf = db.keyframe(i)
        record = db.file.keyframe(i)
        # every cached point is observed by the keyframe with a track of at least 3
        assert set(record.point_index) <= set(model.observed_points(i, 3))
        assert 0.8 * len(model.observed_points(i, 3)) < len(kf.p3d)
        np.testing.assert_allclose(kf.p3d.numpy(), model.points3D[record.point_index])
        for f in kf.features:
            torch.testing.assert_close(f.norm(dim=-1), torch.ones(len(f)))
    mtime = path.stat().st_mtime_ns
    again = MapDatabase.build(
        path, sfm, images, TextureNet(), DatabaseOptions(pad=2), progress=False
    )
    assert path.stat().st_mtime_ns == mtime  # reused, not rebuilt
    torch.testing.assert_close(again.global_descriptors, db.global_descriptors)


def test_invalidation_weights_images_options(tmp_path, small_map):
    sfm, images, model = small_map
    path = tmp_path / "db.h5"
    MapDatabase.build(path, sfm, images, TextureNet(seed=0), progress=False)
    first = read_fingerprint(path)
    with pytest.raises(ValueError, match="built with other network weights"):
        MapDatabase.build(path, sfm, images, TextureNet(seed=1), progress=False)
    MapDatabase.build(path, sfm, images, TextureNet(seed=1), rebuild=True, progress=False)
    assert read_fingerprint(path)["weights"] != first["weights"]

    # a changed image invalidates the cache (rebuilt without asking)
    before = DatabaseFile(path).keyframe(0).hypercolumn
    from dran_lightning.io.images import write_image

    write_image(images / model.image_names[0], smooth_texture((320, 240), 99))
    os.utime(images / model.image_names[0], ns=(1, 1))
    db = MapDatabase.build(path, sfm, images, TextureNet(seed=1), progress=False)
    assert not np.allclose(db.file.keyframe(0).hypercolumn[:10], before[:10])

    half = MapDatabase.build(
        path, sfm, images, TextureNet(seed=1), DatabaseOptions(half=True), progress=False
    )
    assert half.file.keyframe(0).hypercolumn.dtype == np.float16
    assert half.keyframe(0).hypercolumn.dtype == torch.float32


def test_build_resumes_after_interruption(tmp_path, small_map, monkeypatch):
    sfm, images, _ = small_map
    path = tmp_path / "db.h5"
    original = database_module.process_keyframe
    calls = []

    def failing(model, index, *args):
        calls.append(index)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(model, index, *args)

    monkeypatch.setattr(database_module, "process_keyframe", failing)
    with pytest.raises(KeyboardInterrupt):
        MapDatabase.build(path, sfm, images, TextureNet(), progress=False)
    assert not path.exists() and path.with_name("db.h5.partial").exists()
    calls.clear()
    monkeypatch.setattr(
        database_module, "process_keyframe", lambda *a: calls.append(a[1]) or original(*a)
    )
    db = MapDatabase.build(path, sfm, images, TextureNet(), progress=False)
    assert calls == [2, 3] and len(db) == 4
    assert not path.with_name("db.h5.partial").exists()


def test_bad_inputs(tmp_path, small_map):
    sfm, images, model = small_map
    (images / model.image_names[2]).unlink()
    with pytest.raises(FileNotFoundError, match=r"1 of 4 images .* absent .*db/002.png"):
        MapDatabase.build(tmp_path / "db.h5", sfm, images, TextureNet(), progress=False)
    (images / model.image_names[2]).write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"keyframe 'db/002\.png'.*cannot decode"):
        MapDatabase.build(tmp_path / "db.h5", sfm, images, TextureNet(), progress=False)
    with pytest.raises(FileNotFoundError, match="map database not found"):
        MapDatabase(tmp_path / "nothing.h5")
    (tmp_path / "junk.h5").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable HDF5 map database"):
        MapDatabase(tmp_path / "junk.h5")
    with pytest.raises(ValueError, match="hypercolumn must be"):
        DatabaseOptions(hypercolumn="medium")
