"""The compact storage of the map database: its records, its matching, its size."""

import logging

import h5py
import numpy as np
import pytest
import torch

from dran_lightning.io.database_file import (
    CompactLayout,
    CompactRecord,
    DatabaseFile,
    DatabaseWriter,
    KeyframeRecord,
    read_fingerprint,
)
from dran_lightning.localization import DatabaseOptions, MapDatabase
from dran_lightning.localization.database import COMPACT_ENERGY, fit_basis
from dran_lightning.localization.matching import match_sparse_to_dense
from tests.localization.helpers import TextureNet

LEVEL_CHANNELS = (32, 128, 128)


def _record(rng, num_points, channels, num_model_points=None, relu=True):
    """A keyframe record of unit features and positive hypercolumns with a large common
    component: post-ReLU (full rank) or, without ``relu``, of rank 48."""
    mixing = np.abs(rng.normal(size=(48, channels)))
    if relu:
        hypercolumn = np.maximum(rng.normal(size=(num_points, 48)) @ mixing, 1e-3)
    else:
        hypercolumn = np.abs(rng.normal(size=(num_points, 48))) @ mixing
    hypercolumn = hypercolumn.astype(np.float32)
    hypercolumn /= np.linalg.norm(hypercolumn, axis=1, keepdims=True)
    features = []
    for c in LEVEL_CHANNELS:
        f = rng.normal(size=(num_points, c)).astype(np.float32)
        features.append(f / np.linalg.norm(f, axis=1, keepdims=True))
    total = num_model_points or 3 * num_points
    point_index = np.sort(rng.choice(total, num_points, replace=False))
    return KeyframeRecord(
        point_index=point_index,
        p3d=rng.normal(size=(num_points, 3)),
        hypercolumn=hypercolumn,
        features=tuple(features),
        confidences=tuple(rng.uniform(0, 1, num_points).astype(np.float32) for _ in range(3)),
        global_descriptor=rng.normal(size=512).astype(np.float32),
        lm_valid=rng.uniform(size=num_points) > 0.1,
    )


def test_compact_record_round_trip_within_the_quantisation_bound():
    rng = np.random.default_rng(0)
    record = _record(rng, 200, 256)
    basis = fit_basis(record.hypercolumn)
    assert basis.shape[0] == 256 and basis.shape[1] <= 256
    np.testing.assert_allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-5)
    compact = CompactRecord.encode(record, basis)
    assert compact.point_index.dtype == np.int32 and compact.hypercolumn.dtype == np.int8
    assert compact.confidences.dtype == np.uint8
    # coordinates: within half a quantisation step (max |c| / 127) of the exact projection
    exact = record.hypercolumn @ basis
    step = np.abs(exact).max(axis=1) / 127
    error = np.abs(compact.coordinates() - exact)
    assert (error <= 0.5 * step[:, None] * (1 + 1e-5)).all()
    assert error.max() > 0.1 * step.max()  # the bound is tight, not vacuous
    # the subspace keeps COMPACT_ENERGY of the (unit) samples' energy it was fitted on
    residual = record.hypercolumn - exact @ basis.T
    assert np.square(residual).sum(axis=1).mean() <= 1.0001 * (1 - COMPACT_ENERGY)
    # and the orthonormal basis carries the rounding of the coordinates over unchanged
    rounding = np.linalg.norm(compact.coordinates() @ basis.T - exact @ basis.T, axis=1)
    assert (rounding <= 0.5 * step * np.sqrt(basis.shape[1]) * (1 + 1e-4)).all()
    for level, f in enumerate(record.features):
        scale = np.abs(f).max(axis=1) / 127
        # unit rows within 0.5 step per value before re-normalising, so within sqrt(C) steps
        bound = np.sqrt(f.shape[1]) * scale * (1 + 1e-5)
        assert (np.linalg.norm(compact.feature_values(level) - f, axis=1) <= bound).all()
        np.testing.assert_allclose(np.linalg.norm(compact.feature_values(level), axis=1), 1, 1e-5)
        confidence = compact.confidence_values(level)
        assert np.abs(confidence - record.confidences[level]).max() <= 1 / 510 + 1e-7
    np.testing.assert_array_equal(compact.lm_valid, record.lm_valid)
    np.testing.assert_array_equal(compact.point_index, record.point_index)


def test_matching_a_compact_map_gives_the_exact_matches():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    channels, h, w = 256, 24, 32
    record = _record(rng, 600, channels)
    cells = torch.from_numpy(record.hypercolumn[:400].copy())  # the query sees 400 of the points
    query = torch.cat([cells, torch.from_numpy(_record(rng, h * w - 400, channels).hypercolumn)])
    query = query[torch.randperm(h * w)]
    query = query + 0.02 * torch.randn_like(query).abs()
    query = (query / query.norm(dim=1, keepdim=True)).T.reshape(channels, h, w)
    basis = fit_basis(record.hypercolumn)
    compact = CompactRecord.encode(record, basis)
    points = torch.from_numpy(record.hypercolumn)[None]
    coordinates = torch.from_numpy(compact.coordinates())[None]
    for center in (False, True):
        exact = match_sparse_to_dense(points, query, factor=0.05, center=center)
        ours = match_sparse_to_dense(
            coordinates, query, factor=0.05, center=center, basis=torch.from_numpy(basis)
        )
        assert exact.valid.sum() > 200
        same = (exact.valid & ours.valid & (exact.cell == ours.cell)).sum()
        assert same >= 0.95 * exact.valid.sum()
        assert (ours.valid & ~exact.valid).sum() <= 0.05 * exact.valid.sum()
        both = exact.valid & ours.valid
        torch.testing.assert_close(ours.score[both], exact.score[both], atol=0.02, rtol=0)
        # unquantised coordinates of points inside the subspace: the product is the exact one
        inside = torch.from_numpy(record.hypercolumn @ basis)[None]
        projected = match_sparse_to_dense(
            inside @ torch.from_numpy(basis).T, query, factor=0.05, center=center
        )
        again = match_sparse_to_dense(
            inside, query, factor=0.05, center=center, basis=torch.from_numpy(basis)
        )
        torch.testing.assert_close(again.score, projected.score, atol=1e-5, rtol=0)
        assert (again.valid == projected.valid).float().mean() > 0.995
    with pytest.raises(ValueError, match=r"basis must be \(C, d\) with d = 7"):
        match_sparse_to_dense(coordinates[..., :7], query, basis=torch.from_numpy(basis))


def _compact_file(path, records, layout):
    num = len(records)
    with DatabaseWriter(
        path, {"test": 1}, {}, [f"{i}.png" for i in range(num)], np.zeros((num, 10)),
        np.tile(np.eye(3), (num, 1, 1)), np.zeros((num, 3)), layout=lambda: layout,
    ) as writer:  # fmt: skip
        for i, record in enumerate(records):
            writer.write(i, record, {"sha256": str(i)})
        writer.finalize()
    return path.stat().st_size


def test_compact_file_is_under_1kb_per_observation_at_full_width(tmp_path):
    """The largest basis (576 of 2048 channels) and 1,000 observations per keyframe, 3 per
    point: the bytes each observation adds, and the file of 100 keyframes they make with the
    fixed part (the basis, 4.7 MB)."""
    rng = np.random.default_rng(2)
    per_keyframe, num_points = 1000, 2000
    records = [_record(rng, per_keyframe, 2048, 3 * num_points) for _ in range(6)]
    basis = np.linalg.qr(rng.normal(size=(2048, 576)))[0].astype(np.float32)
    layout = CompactLayout(basis, rng.normal(size=(num_points * 3, 3)))
    small = _compact_file(tmp_path / "small.h5", records[:3], layout)
    large = _compact_file(tmp_path / "db.h5", records, layout)
    per_observation = (large - small) / (3 * per_keyframe)
    fixed = small - 3 * per_keyframe * per_observation
    assert 576 + 288 < per_observation < 1000
    assert basis.nbytes < fixed < basis.nbytes + layout.points3D.nbytes + 50_000
    assert per_observation + fixed / (100 * per_keyframe) <= 1024
    path = tmp_path / "db.h5"
    opened = DatabaseFile(path)
    assert opened.storage == "compact" and opened.layout.basis.shape == (2048, 576)
    np.testing.assert_array_equal(
        opened.keyframe_points(3), layout.points3D[records[3].point_index]
    )


def test_the_storage_is_in_the_fingerprint_and_a_change_rebuilds(tmp_path, small_map, caplog):
    sfm, images, _ = small_map
    path = tmp_path / "db.h5"
    net = TextureNet()
    compact = MapDatabase.build(path, sfm, images, net, progress=False)
    assert compact.options.storage == "compact" and compact.basis is not None
    assert "compact storage" in compact.describe()
    kf = compact.keyframe(0)
    assert kf.hypercolumn.shape[1] == compact.basis.shape[1]
    compact.close()
    assert read_fingerprint(path)["options"]["storage"] == "compact"
    with h5py.File(path, "r") as f:
        assert f.attrs["storage"] == "compact" and "p3d" not in f["keyframes/0"]
    with caplog.at_level(logging.INFO):
        exact = MapDatabase.build(path, sfm, images, net, DatabaseOptions(storage="exact"),
                                  progress=False)  # fmt: skip
    assert "is out of date (options: storage compact -> exact)" in caplog.text
    assert exact.basis is None and exact.options.storage == "exact"
    assert "exact storage (float32)" in exact.describe()
    np.testing.assert_allclose(exact.keyframe(0).p3d.numpy(), kf.p3d.numpy())
    with pytest.raises(ValueError, match="pass storage='exact'"):
        DatabaseOptions(half=True)
    with pytest.raises(ValueError, match="storage must be one of"):
        DatabaseOptions(storage="tiny")


def test_the_retrieval_shortlist_reads_a_compact_map_in_its_channels():
    from types import SimpleNamespace

    from dran_lightning.localization.retrieval import ShortlistIndex

    rng = np.random.default_rng(3)
    rows = [torch.from_numpy(_record(rng, 300, 128, relu=False).hypercolumn) for _ in range(3)]
    basis = torch.from_numpy(fit_basis(torch.cat(rows).numpy()))
    assert basis.shape[1] < 128
    inside = [r @ basis @ basis.T for r in rows]  # rows the subspace holds exactly
    query = torch.cat(inside)[::2].T.reshape(128, 15, 30)

    class Database(list):  # the keyframes' hypercolumns, as a MapDatabase gives them
        def __init__(self, hypercolumns, basis):
            super().__init__(hypercolumns)
            self.basis = basis

        def keyframe(self, index):
            return SimpleNamespace(hypercolumn=self[index])

    def scores(database):
        return ShortlistIndex.build(database, dtype=torch.float32).scores([0, 1, 2], query)

    exact = scores(Database(inside, None))
    compact = scores(Database([r @ basis for r in inside], basis))
    assert min(exact) > 0.5 and compact == pytest.approx(exact, abs=1e-5)
