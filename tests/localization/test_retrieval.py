"""The shortlist re-ranking of ``localization.retrieval`` and its option."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from dran_lightning.localization.options import LocalizerOptions, preset_options
from dran_lightning.localization.retrieval import (
    SHORTLIST_CELLS,
    SHORTLIST_POINTS,
    ShortlistIndex,
    best_first,
    best_similarity,
    fused_order,
    projection,
    query_cells,
)


class _Database:
    """A stand-in for a MapDatabase: ``keyframe(i).hypercolumn`` of given rows (exact storage:
    no basis)."""

    basis = None

    def __init__(self, rows: list[torch.Tensor], basis: torch.Tensor | None = None):
        self.rows, self.basis = rows, basis

    def __len__(self) -> int:
        return len(self.rows)

    def keyframe(self, index: int):
        return SimpleNamespace(hypercolumn=self.rows[index])


def local_scores(database, keyframes, hypercolumn) -> list[float]:
    """The scores without the index's float16 rounding."""
    index = ShortlistIndex.build(database, dtype=torch.float32)
    return index.scores(keyframes, hypercolumn)


def formula_score(rows: torch.Tensor, hypercolumn: torch.Tensor) -> float:
    """The module docstring's score, written out for a query of at most ``SHORTLIST_CELLS``
    cells: ``SHORTLIST_POINTS`` of the rows, evenly spaced, against every cell."""
    if len(rows) > SHORTLIST_POINTS:
        rows = rows[torch.linspace(0, len(rows) - 1, SHORTLIST_POINTS).round().long()]
    project, cells = projection(len(hypercolumn)), hypercolumn.reshape(len(hypercolumn), -1).T
    mean = cells.mean(dim=0)
    centred = lambda x: torch.nn.functional.normalize((x - mean) @ project, dim=1)  # noqa: E731
    return float((centred(rows) @ centred(cells).T).max(dim=1).values.mean())


def test_best_similarity_is_the_mean_of_each_points_best_cosine():
    cells = torch.eye(4)
    points = torch.tensor([[1.0, 0, 0, 0], [0.6, 0.8, 0, 0], [0, 0, -1.0, 0]])
    # best cosines: 1 (cell 0), 0.8 (cell 1), 0 (cells 0, 1 and 3 are orthogonal to point 2)
    assert best_similarity(points, cells) == pytest.approx((1.0 + 0.8 + 0.0) / 3)
    assert best_similarity(points[:0], cells) == -math.inf


def test_the_fused_order_sums_the_descriptor_rank_and_the_score_rank():
    keyframes = [10, 11, 12, 13]  # descriptor order
    # score ranks 3, 2, 0, 1: sums 3, 3, 2, 4 -> 12 first, then 10 and 11 in descriptor order
    assert fused_order(keyframes, [0.1, 0.2, 0.9, 0.5]) == [12, 10, 11, 13]
    # a keyframe first by both stays first; the last by both stays last
    assert fused_order(keyframes, [0.9, 0.5, 0.4, 0.1]) == keyframes
    assert fused_order([], []) == []


def test_the_projection_is_orthonormal_and_the_same_every_time():
    basis = projection(64)
    torch.testing.assert_close(basis.T @ basis, torch.eye(32), atol=1e-5, rtol=0)
    assert torch.equal(basis, projection.__wrapped__(64))
    assert projection(12).shape == (12, 12)  # fewer channels than dimensions: all of them


def test_a_keyframe_that_sees_the_query_moves_ahead_of_look_alikes():
    generator = torch.Generator().manual_seed(3)
    channels, h, w = 64, 12, 16
    hypercolumn = torch.randn(channels, h, w, generator=generator)
    cells = hypercolumn.reshape(channels, -1).T
    seen = cells[torch.randperm(h * w, generator=generator)[:150]]  # points the query sees
    seen = seen + 0.1 * torch.randn(seen.shape, generator=generator)
    elsewhere = [torch.randn(400, channels, generator=generator) for _ in range(3)]
    database = _Database([*elsewhere, seen])
    # descriptor order: the three look-alikes first, the keyframe of the place last
    keyframes = [0, 1, 2, 3]
    assert best_first(keyframes, local_scores(database, keyframes, hypercolumn))[0] == 3
    # more points than the score reads are subsampled, and an empty keyframe scores 0
    database = _Database([torch.zeros(0, channels), seen.repeat(3, 1)])
    assert len(database.rows[1]) > SHORTLIST_POINTS
    assert best_first([0, 1], local_scores(database, [0, 1], hypercolumn)) == [1, 0]


def test_query_cells_are_pooled_to_the_cell_budget_and_centred():
    generator = torch.Generator().manual_seed(4)
    project = projection(64)
    whole = torch.randn(64, 60, 80, generator=generator)  # 4,800 cells: kept whole
    cells, shift = query_cells(whole, project)
    assert cells.shape == (SHORTLIST_CELLS, 32)
    torch.testing.assert_close(shift, whole.mean(dim=(1, 2)) @ project)
    first = whole[:, 0, 0] @ project - shift
    torch.testing.assert_close(cells[0], first / first.norm())
    large = torch.randn(64, 150, 190, generator=generator)  # 28,500 cells: 3 x 3 means
    cells, shift = query_cells(large, project)
    assert cells.shape == (50 * 63, 32)
    first = large[:, :3, :3].mean(dim=(1, 2)) @ project - shift
    torch.testing.assert_close(cells[0], first / first.norm())
    torch.testing.assert_close(cells.norm(dim=1), torch.ones(len(cells)))


def test_the_shortlist_option_is_checked_and_off_in_the_reference_presets():
    with pytest.raises(ValueError, match="retrieval_shortlist"):
        LocalizerOptions(retrieval_shortlist=-1)
    assert LocalizerOptions().retrieval_shortlist == 50
    assert preset_options("reference", retrieval_shortlist=50).retrieval_shortlist == 50
    assert preset_options("reference").retrieval_shortlist == 0
    assert preset_options("reference-aachen", whitening_file="lw.pth").retrieval_shortlist == 0


def test_a_compact_database_scores_as_its_rows_in_full():
    generator = torch.Generator().manual_seed(5)
    channels, dims = 64, 24
    basis, _ = torch.linalg.qr(torch.randn(channels, dims, generator=generator))
    hypercolumn = torch.randn(channels, 10, 12, generator=generator)
    coordinates = [torch.randn(300, dims, generator=generator) for _ in range(4)]
    cells = hypercolumn.reshape(channels, -1).T
    coordinates.append(cells[:100] @ basis)  # the place, as coordinates in the basis
    full = _Database([c @ basis.T for c in coordinates])
    compact = _Database(coordinates, basis)
    keyframes = [0, 1, 2, 3, 4]
    assert local_scores(compact, keyframes, hypercolumn) == pytest.approx(
        local_scores(full, keyframes, hypercolumn), abs=1e-5
    )
    assert best_first(keyframes, local_scores(compact, keyframes, hypercolumn))[0] == 4


def test_the_index_scores_as_the_records_and_is_kept_beside_the_database(tmp_path):
    generator = torch.Generator().manual_seed(7)
    channels = 64
    hypercolumn = torch.randn(channels, 10, 12, generator=generator)
    cells = hypercolumn.reshape(channels, -1).T
    rows = [torch.randn(300, channels, generator=generator) for _ in range(3)]
    rows += [cells[:90] + 0.05 * torch.randn(90, channels, generator=generator), rows[0][:0]]
    database = _Database(rows)
    index = ShortlistIndex.build(database)
    assert index.rows.shape == (5, SHORTLIST_POINTS, 32) and index.counts.tolist() == [
        256, 256, 256, 90, 0,
    ]  # fmt: skip
    exact = [formula_score(r, hypercolumn) for r in rows[:4]]
    indexed = index.scores(range(5), hypercolumn)
    assert indexed[4] == -math.inf and indexed[3] == max(indexed)
    assert indexed[:4] == pytest.approx(exact, abs=2e-3)  # float16 rows
    assert local_scores(database, range(4), hypercolumn) == pytest.approx(exact, abs=1e-5)
    database.path = tmp_path / "map.h5"
    database.path.write_bytes(b"records")
    first = ShortlistIndex.of(database)
    assert (tmp_path / "map.h5.shortlist.pt").is_file()
    indexed = first.scores([0, 1, 2, 3, 4], hypercolumn)
    assert first.rerank([0, 1, 2, 3, 4], hypercolumn) == fused_order([0, 1, 2, 3, 4], indexed)
    assert first.rerank([3, 0, 1, 2, 4], hypercolumn)[0] == 3  # first by both
    assert ShortlistIndex.of(database) is first  # one index per open database
    database.rows = [r[:0] for r in rows]  # read again, it would score nothing
    other = _Database(database.rows)
    other.path = database.path
    assert torch.equal(ShortlistIndex.of(other).rows, first.rows)  # read from beside the file
    database.path.write_bytes(b"other records")  # a changed file: built again
    changed = _Database(database.rows)
    changed.path = database.path
    assert ShortlistIndex.of(changed).counts.tolist() == [0] * 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.h5", "map.h5.shortlist.pt"]
    (tmp_path / "map.h5.shortlist.pt").write_bytes(b"cut off")  # unreadable: built again
    again = _Database(rows)
    again.path = database.path
    assert ShortlistIndex.of(again).counts.tolist() == [256, 256, 256, 90, 0]


def test_whitening_shrinkage_is_checked_and_zero_in_the_reference_presets():
    with pytest.raises(ValueError, match="whitening_shrinkage"):
        LocalizerOptions(whitening="pca", whitening_shrinkage=-1.0)
    assert preset_options("reference", whitening_shrinkage=4.0).whitening_shrinkage == 4.0
    assert preset_options("reference").whitening_shrinkage == 0.0
