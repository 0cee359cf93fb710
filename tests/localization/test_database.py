import logging
import os
import threading
import time

import cv2
import h5py
import numpy as np
import pytest
import torch

import dran_lightning.localization.database as database_module
from dran_lightning.io.colmap import read_model
from dran_lightning.io.database_file import DamagedDatabaseError, DatabaseFile, read_fingerprint
from dran_lightning.io.file_lock import BuildLock
from dran_lightning.localization import DatabaseOptions, Localizer, LocalizerOptions, MapDatabase
from tests.localization.helpers import (
    TextureNet,
    make_reconstruction,
    smooth_texture,
    write_images,
)


def test_build_contents_and_cache_reuse(tmp_path, small_map):
    sfm, images, model = small_map
    path = tmp_path / "db.h5"
    db = MapDatabase.build(path, sfm, images, TextureNet(), DatabaseOptions(pad=2), progress=False)
    assert db.names == model.image_names and len(db) == 4
    # the regional descriptor: the 4 quarters of the 24-channel hypercolumn
    assert db.global_descriptors.shape == (4, 96)
    for i in range(4):
        kf = db.keyframe(i)
        record = db.file.keyframe(i)
        # every cached point is observed by the keyframe with a track of at least 3
        assert set(record.point_index) <= set(model.observed_points(i, 3))
        assert 0.8 * len(model.observed_points(i, 3)) < len(kf.p3d)
        np.testing.assert_allclose(kf.p3d.numpy(), model.points3D[record.point_index])
        for f in kf.features:
            torch.testing.assert_close(f.norm(dim=-1), torch.ones(len(f)))
    options = DatabaseOptions(pad=2, descriptor="global")
    glob = MapDatabase.build(tmp_path / "g.h5", sfm, images, TextureNet(), options, progress=False)
    assert glob.global_descriptors.shape == (4, 48)  # the network's own descriptor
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
        path,
        sfm,
        images,
        TextureNet(seed=1),
        DatabaseOptions(storage="exact", half=True),
        progress=False,
    )
    assert half.file.keyframe(0).hypercolumn.dtype == np.float16
    assert half.keyframe(0).hypercolumn.dtype == torch.float32


#: The exact storage, for the tests that count the keyframes a build computes (a compact build
#: also runs the network on the keyframes its basis is fitted on).
EXACT = DatabaseOptions(storage="exact")


def test_build_resumes_after_interruption(tmp_path, small_map, monkeypatch):
    sfm, images, _ = small_map
    path = tmp_path / "db.h5"
    original = database_module.process_keyframes
    calls = []

    def failing(model, items, *args):
        calls.extend(item.index for item in items)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(model, items, *args)

    monkeypatch.setattr(database_module, "process_keyframes", failing)
    with pytest.raises(KeyboardInterrupt):
        MapDatabase.build(path, sfm, images, TextureNet(), EXACT, progress=False)
    assert not path.exists() and path.with_name("db.h5.partial").exists()
    monkeypatch.undo()
    calls = _count_computed(monkeypatch)
    db = MapDatabase.build(path, sfm, images, TextureNet(), EXACT, progress=False)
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


def _build(path, small_map, rebuild=False, **options):
    sfm, images, _ = small_map
    return MapDatabase.build(
        path, sfm, images, TextureNet(), DatabaseOptions(**options), rebuild, progress=False
    )


def _records(db):
    return [db.file.keyframe(i) for i in range(len(db))]


def _assert_same_records(a, b):
    for x, y in zip(a, b, strict=True):
        for name, value in x.arrays().items():
            np.testing.assert_array_equal(value, y.arrays()[name], err_msg=name)


def _count_computed(monkeypatch):
    original, calls = database_module.process_keyframes, []

    def counted(model, items, *args):
        calls.extend(item.index for item in items)
        return original(model, items, *args)

    monkeypatch.setattr(database_module, "process_keyframes", counted)
    return calls


@pytest.mark.parametrize("storage", ["exact", "compact"])
def test_garbage_over_a_record_is_found_and_recomputed(tmp_path, small_map, caplog, storage):
    path = tmp_path / "db.h5"
    good = _records(_build(path, small_map, storage=storage))
    with h5py.File(path, "r") as f:
        offset = f["keyframes/1/hypercolumn"].id.get_offset()
    size = path.stat().st_size
    with open(path, "r+b") as f:  # the case: header intact, data arrays overwritten
        f.seek(offset + 64)
        f.write(np.random.default_rng(0).bytes(512))
    assert path.stat().st_size == size
    with pytest.raises(DamagedDatabaseError, match=r"keyframe record 1: checksum mismatch"):
        MapDatabase(path).keyframe(1)
    db = _build(path, small_map, storage=storage)  # opens: the file's own arrays are intact
    with caplog.at_level(logging.WARNING):
        kf = db.keyframe(1)
    assert "keyframe record 1: checksum mismatch" in caplog.text and "recomputing" in caplog.text
    # the repair keeps the file's basis: the other records stay valid, the new one is the same
    stored = good[1].hypercolumn if storage == "exact" else good[1].coordinates()
    torch.testing.assert_close(kf.hypercolumn, torch.from_numpy(stored))
    _assert_same_records(_records(MapDatabase(path)), good)  # the file itself was rewritten


def test_garbage_inside_the_file_is_rebuilt_with_or_without_rebuild(tmp_path, small_map, caplog):
    path = tmp_path / "db.h5"
    good = _records(_build(path, small_map))
    with h5py.File(path, "r") as f:
        group = h5py.h5o.get_info(f["keyframes"].id).addr
    with open(path, "r+b") as f:  # the group index of the keyframes: a KeyError before
        f.seek(group)
        f.write(b"\xff" * 64)
    with caplog.at_level(logging.WARNING):
        db = _build(path, small_map)
        for i in range(len(db)):
            db.keyframe(i)
    _assert_same_records(_records(db), good)
    assert "unreadable keyframes" in caplog.text and "recomputing it" in caplog.text

    path.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 40)  # garbage with a header
    partial = path.with_name("db.h5.partial")
    partial.write_bytes(b"garbage")
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        _assert_same_records(_records(_build(path, small_map, rebuild=True)), good)
    assert "is not usable" not in caplog.text  # rebuild never opened the garbage file
    path.write_bytes(b"garbage")
    with caplog.at_level(logging.WARNING):
        _assert_same_records(_records(_build(path, small_map)), good)
    assert caplog.text.count("is not usable") == 1 and "rebuilding it" in caplog.text  # once


def test_same_size_image_change_with_restored_mtime(tmp_path, small_map, monkeypatch):
    _, images, model = small_map
    name = images / model.image_names[0]
    cv2.imwrite(str(name), (255 * smooth_texture((320, 240), 0)).astype(np.uint8),
                [cv2.IMWRITE_PNG_COMPRESSION, 0])  # fmt: skip
    path = tmp_path / "db.h5"
    before = _records(_build(path, small_map))
    stat = name.stat()
    changed = (255 * smooth_texture((320, 240), 7)).astype(np.uint8)
    cv2.imwrite(str(name), changed, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    os.utime(name, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert name.stat().st_size == stat.st_size and name.stat().st_mtime_ns == stat.st_mtime_ns
    calls = _count_computed(monkeypatch)
    after = _records(_build(path, small_map))
    assert calls == [0]  # only the changed keyframe is recomputed, the others are copied
    assert not np.allclose(after[0].hypercolumn[:20], before[0].hypercolumn[:20])
    _assert_same_records(after[1:], before[1:])

    os.utime(name, ns=(1, 1))  # touched, same content: hashed, nothing recomputed or rewritten
    mtime = path.stat().st_mtime_ns
    _build(path, small_map)
    assert calls == [0] and path.stat().st_mtime_ns == mtime


def test_one_database_per_hypercolumn_kind(tmp_path, small_map, stub_model, cache_home):
    sfm, images, _ = small_map
    path = tmp_path / "db.h5"
    _build(path, small_map)
    mtime = path.stat().st_mtime_ns
    with pytest.raises(ValueError, match="holds full hypercolumns, not light ones"):
        _build(path, small_map, hypercolumn="light")
    assert path.stat().st_mtime_ns == mtime  # the issue: --mode light overwrote it silently
    assert _build(path, small_map, rebuild=True, hypercolumn="light").options.hypercolumn == "light"

    def dataset():
        return sorted(p for p in tmp_path.rglob("*") if cache_home not in (p, *p.parents))

    before = dataset()
    full = Localizer(stub_model, LocalizerOptions(lm_iters=2))
    light = Localizer(stub_model, LocalizerOptions(mode="light", lm_iters=2))
    for loc, kind in ((full, "full"), (light, "light")):
        db = loc.load_map(sfm, images, progress=False)
        assert db.path == cache_home / "dran_lightning" / "databases" / db.path.parent.name / (
            f"dran-{kind}.h5"
        )
        assert db.options.hypercolumn == kind
    assert full.database.path.parent == light.database.path.parent
    # nothing is written next to the model or the images (they may be read-only)
    assert dataset() == before
    other = MapDatabase.default_path(sfm, tmp_path / "elsewhere", "full")
    assert other.parent != full.database.path.parent


def test_partial_build_survives_fixing_one_image(tmp_path, small_map, monkeypatch):
    _, images, model = small_map
    bad = images / model.image_names[1]
    content = bad.read_bytes()
    bad.write_bytes(b"not a png")
    (images / model.image_names[3]).write_bytes(b"nor this")
    path = tmp_path / "db.h5"
    with pytest.raises(ValueError, match=r"2 of 4 keyframes .*db/001\.png.*db/003\.png"):
        _build(path, small_map)
    assert read_fingerprint(path.with_name("db.h5.partial")) is not None
    bad.write_bytes(content)
    write_images(images, [model.image_names[3]], (320, 240), seed=3)
    calls = _count_computed(monkeypatch)
    assert len(_build(path, small_map)) == 4
    assert calls == [1, 3]  # keyframes 0 and 2 came from the partial build


def test_all_points_dropped_warns(tmp_path, caplog):
    sfm, _, _ = make_reconstruction(tmp_path, num_images=2, num_points=100)
    model = read_model(sfm)
    write_images(tmp_path / "images", list(model.image_names), (320, 240))
    with caplog.at_level(logging.WARNING):
        db = MapDatabase.build(tmp_path / "db.h5", sfm, tmp_path / "images", TextureNet(),
                               progress=False)  # fmt: skip
    assert "none of the" in caplog.text and "min_track_length" in caplog.text
    assert sum(len(db.keyframe(i).p3d) for i in range(2)) == 0


def test_waiting_for_a_lock_holder(tmp_path, small_map, monkeypatch, caplog):
    path = tmp_path / "db.h5"
    lock = BuildLock(tmp_path / "db.h5.lock", timeout=60)
    monkeypatch.setenv("DRAN_DATABASE_LOCK_TIMEOUT", "0.5")
    with (
        lock,
        pytest.raises(TimeoutError, match=r"db\.h5\.lock: process \d+ on .* holds this lock"),
    ):
        _build(path, small_map)
    monkeypatch.setenv("DRAN_DATABASE_LOCK_TIMEOUT", "-1")
    with pytest.raises(ValueError, match="DRAN_DATABASE_LOCK_TIMEOUT must be a positive"):
        _build(path, small_map)

    # a holder that keeps writing is waited for beyond the timeout
    monkeypatch.setenv("DRAN_DATABASE_LOCK_TIMEOUT", "2")
    lock.acquire()
    partial = path.with_name("db.h5.partial")

    def holder():
        for i in range(15):
            partial.write_bytes(b"x" * (i + 1))
            time.sleep(0.2)
        partial.unlink()
        lock.release()

    thread = threading.Thread(target=holder)
    start = time.monotonic()
    thread.start()
    with caplog.at_level(logging.WARNING):
        db = _build(path, small_map)
    thread.join()
    assert time.monotonic() - start > 3 and len(db) == 4
    assert "is being built by process" in caplog.text


def test_exif_orientation_ignored_for_map_and_queries(tmp_path, small_map, stub_model):
    from dran_lightning.io.lists import QueryEntry
    from tests.io.test_images import with_exif_orientation

    sfm, images, model = small_map
    for i, name in ((2, model.image_names[2]), (2, "query/rotated.jpg")):
        rgb = (255 * smooth_texture((320, 240), i)).astype(np.uint8)[..., ::-1]
        jpeg = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 98])[1].tobytes()
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        (images / name).write_bytes(with_exif_orientation(jpeg, 6))
    loc = Localizer(stub_model, LocalizerOptions(num_candidates=2, lm_iters=10))
    loc.load_map(sfm, images, tmp_path / "db.h5", progress=False)  # the keyframe fits its camera
    entry = QueryEntry("query/rotated.jpg", "PINHOLE", 320, 240, (200.0, 200.0, 160.0, 120.0))
    (result,) = loc.localize_list([entry], images)
    assert result.status != "failed", result.message  # before: "image is 240x320 but ..."
    assert result.keyframe == model.image_names[2]
    dR, dt = (result.q_from_world.inv() @ database_module.Pose(
        torch.from_numpy(model.R_cam_from_world[2]), torch.from_numpy(model.t_cam_from_world[2])
    )).magnitude()  # fmt: skip
    assert float(dR) < 1.0 and float(dt) < 0.1


def test_a_record_that_cannot_be_rewritten_is_an_error(tmp_path, small_map, monkeypatch):
    path = tmp_path / "db.h5"
    db = _build(path, small_map)
    with h5py.File(path, "r") as f:
        offset = f["keyframes/2/point_index"].id.get_offset()
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(b"\xff" * 16)

    def read_only(self):
        raise PermissionError(f"[Errno 13] Permission denied: '{self.path}'")

    monkeypatch.setattr(BuildLock, "acquire", read_only)
    with pytest.raises(DamagedDatabaseError, match=r"record 2: checksum .* cannot be rewritten"):
        db.keyframe(2)
    assert len(db.keyframe(1).p3d) > 0  # the database stays open for the intact records


def test_shares_of_two_ranks_merge_into_the_one_process_file(tmp_path, small_map, monkeypatch):
    sfm, images, _ = small_map
    single = tmp_path / "single.h5"
    MapDatabase.build(single, sfm, images, TextureNet(), EXACT, progress=False, workers=0).close()
    path = tmp_path / "db.h5"
    calls = _count_computed(monkeypatch)
    for rank in (1, 0):  # each rank its share, in any order
        MapDatabase.build_share(path, sfm, images, TextureNet(), EXACT, rank=rank, world_size=2,
                                progress=False, workers=1)  # fmt: skip
    assert sorted(calls) == [0, 1, 2, 3] and calls[:2] == [1, 3]
    assert sorted(p.name for p in tmp_path.glob("db.h5.rank*.partial")) == [
        "db.h5.rank0.partial", "db.h5.rank1.partial",
    ]  # fmt: skip
    calls.clear()
    db = MapDatabase.build(path, sfm, images, TextureNet(), EXACT, progress=False)
    assert calls == [] and len(db) == 4
    db.close()
    assert path.read_bytes() == single.read_bytes()
    assert not list(tmp_path.glob("*.partial"))
    # a valid database: the ranks compute nothing
    MapDatabase.build_share(path, sfm, images, TextureNet(), EXACT, rank=0, world_size=2,
                            progress=False)  # fmt: skip
    assert calls == [] and not list(tmp_path.glob("*.partial"))
    with pytest.raises(ValueError, match="rank 2 is not one of 2 processes"):
        MapDatabase.build_share(path, sfm, images, TextureNet(), rank=2, world_size=2)


def test_a_share_of_other_inputs_is_not_merged(tmp_path, small_map, monkeypatch):
    sfm, images, _ = small_map
    path = tmp_path / "db.h5"
    MapDatabase.build_share(path, sfm, images, TextureNet(seed=1), EXACT, rank=0, world_size=2,
                            progress=False)  # fmt: skip
    calls = _count_computed(monkeypatch)
    MapDatabase.build(path, sfm, images, TextureNet(), EXACT, progress=False).close()
    assert calls == [0, 1, 2, 3]  # other weights: the share's records are not taken


def test_compact_shares_take_one_basis_and_merge_into_the_one_process_file(
    tmp_path, small_map, monkeypatch
):
    sfm, images, _ = small_map
    single = tmp_path / "single.h5"
    MapDatabase.build(single, sfm, images, TextureNet(), progress=False).close()
    path = tmp_path / "db.h5"
    calls = _count_computed(monkeypatch)
    for rank in (1, 0):
        MapDatabase.build_share(path, sfm, images, TextureNet(), rank=rank, world_size=2,
                                progress=False)  # fmt: skip
    # rank 1 fits the basis on the 4 keyframes, then computes its share; rank 0 takes its basis
    assert calls == [0, 1, 2, 3, 1, 3, 0, 2]
    calls.clear()
    MapDatabase.build(path, sfm, images, TextureNet(), progress=False).close()
    assert calls == [] and path.read_bytes() == single.read_bytes()


def test_a_keyframe_gets_the_global_descriptor_of_its_image_as_a_query(
    tmp_path, small_map, stub_model
):
    from dran_lightning.io.images import read_image
    from dran_lightning.localization.features import run_network

    sfm, images, model = small_map
    loc = Localizer(stub_model, LocalizerOptions(num_candidates=2))
    db = loc.load_map(
        sfm, images, tmp_path / "db.h5", progress=False, descriptor="global", multiscale=True
    )
    camera = database_module.Camera(torch.from_numpy(model.cameras[1]), model.camera_models[1])
    tensor, _ = loc._prepare_image(read_image(images / model.image_names[1]), camera)
    query = loc._network(tensor[None])[0].global_descriptor
    # the keyframe pass ran on a batch of 4: equal within float32 rounding of the batched filters
    torch.testing.assert_close(query, db.global_descriptors[1], rtol=0, atol=1e-6)
    # a query pass that drifted to one scale would be seen: 2.4e-3 off
    single = run_network(
        stub_model.extractor, tensor[None], "full", (1.0,), None, loc.device, descriptor="global"
    )
    assert float((single.global_descriptor[0] - db.global_descriptors[1]).abs().max()) > 1e-3
