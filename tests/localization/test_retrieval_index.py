"""The map's retrieval index of ``localization.retrieval_index``: whitening, filter, ranking by
the descriptor alone (``retrieval_shortlist=0``; the shortlist: ``test_retrieval.py``)."""

from __future__ import annotations

import pytest
import torch

from dran_lightning.localization import Localizer
from dran_lightning.localization.options import AUTO_PCA_KEYFRAMES, LocalizerOptions
from dran_lightning.localization.retrieval_index import RetrievalIndex, whitening_of
from dran_lightning.models import apply_whitening, fit_pca_whitening


class _Database:
    """A stand-in for a MapDatabase: names, ``(M, D)`` global descriptors and a file."""

    def __init__(self, names: list[str], descriptors: torch.Tensor, path):
        self.names, self.global_descriptors, self.path = names, descriptors, path
        path.write_bytes(b"records")

    def __len__(self) -> int:
        return len(self.names)


def _descriptors(count: int, dims: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(count, dims, generator=generator), dim=1)


def test_the_localizer_learns_its_pca_whitening_with_the_shrinkage():
    descriptors = _descriptors(40, 128, 2)
    localizer = Localizer.from_checkpoint(None, whitening="pca", whitening_shrinkage=4.0)
    weight, _ = whitening_of(descriptors, localizer.options, None, "cpu")
    expected, _ = fit_pca_whitening(descriptors, shrinkage=4.0)
    plain, _ = fit_pca_whitening(descriptors)
    torch.testing.assert_close(weight, expected)
    assert not torch.allclose(weight, plain)


def test_auto_whitening_is_learned_on_large_maps_only():
    large = _descriptors(AUTO_PCA_KEYFRAMES, 64, 3)
    localizer = Localizer.from_checkpoint(None)
    options = localizer.options
    assert options.whitening == "auto" and options.whitening_shrinkage == 0.3
    weight, _ = whitening_of(large, options, None, "cpu")
    expected, _ = fit_pca_whitening(large, shrinkage=0.3)
    torch.testing.assert_close(weight, expected)
    assert whitening_of(large[: AUTO_PCA_KEYFRAMES - 1], options, None, "cpu") is None


def test_pca_whitening_needs_two_keyframes(tmp_path):
    database = _Database(["db/0.png"], _descriptors(1, 8, 4), tmp_path / "db.h5")
    with pytest.raises(ValueError, match="needs at least 2 keyframes, the map has 1"):
        RetrievalIndex.of(
            database, LocalizerOptions(retrieval_shortlist=0, whitening="pca"), None, "cpu"
        )


def test_the_index_ranks_the_allowed_keyframes_and_scores_given_ones(tmp_path):
    descriptors = _descriptors(6, 16, 5)
    names = [f"{'a' if i % 2 else 'b'}/{i}.png" for i in range(6)]
    database = _Database(names, descriptors, tmp_path / "db.h5")
    query = descriptors[3] + 0.1 * descriptors[1]
    options = LocalizerOptions(
        retrieval_shortlist=0, retrieval_top_k=3, num_candidates=2, retrieval_filter="^a/"
    )
    index = RetrievalIndex.of(database, options, None, "cpu")
    assert index.whitening is None and torch.equal(index.descriptors, descriptors)
    assert index.num_allowed == 3 and index.allowed.tolist() == [i % 2 == 1 for i in range(6)]
    retrieval = index.retrieve(query, torch.zeros(4, 2, 2))
    expected = sorted((1, 3, 5), key=lambda i: -float(descriptors[i] @ query))
    assert retrieval.keyframes == tuple(expected) and retrieval.candidates == tuple(expected[:2])
    assert retrieval.scores == pytest.approx([float(descriptors[i] @ query) for i in expected])
    given = index.retrieve(query, torch.zeros(4, 2, 2), (4, 0))
    assert given.keyframes == (4, 0) and given.candidates == (4, 0)
    assert given.scores == pytest.approx([float(descriptors[i] @ query) for i in (4, 0)])
    whitened = RetrievalIndex.of(
        database, LocalizerOptions(retrieval_shortlist=0, whitening="pca"), None, "cpu"
    )
    torch.testing.assert_close(
        whitened.descriptors,
        apply_whitening(descriptors, *fit_pca_whitening(descriptors, shrinkage=0.3)),
    )
    with pytest.raises(ValueError, match=r"retrieval filter '\^c/' matches no keyframe"):
        RetrievalIndex.of(
            database, LocalizerOptions(retrieval_shortlist=0, retrieval_filter="^c/"), None, "cpu"
        )


def test_the_pca_is_kept_beside_the_database_and_fitted_again_when_it_changes(
    tmp_path, monkeypatch
):
    from dran_lightning.localization import retrieval_index

    fits = []

    def counting(descriptors, shrinkage):
        fits.append(shrinkage)
        return fit_pca_whitening(descriptors, shrinkage=shrinkage)

    monkeypatch.setattr(retrieval_index, "fit_pca_whitening", counting)
    database = _Database([f"{i}.png" for i in range(20)], _descriptors(20, 8, 6), tmp_path / "d")
    options = LocalizerOptions(retrieval_shortlist=0, whitening="pca")
    first = RetrievalIndex.of(database, options, None, "cpu")
    again = RetrievalIndex.of(database, options, None, "cpu")
    assert fits == [0.3] and (tmp_path / "d.pca.pt").is_file()  # read back, not fitted
    torch.testing.assert_close(again.descriptors, first.descriptors, rtol=0, atol=0)
    stronger = LocalizerOptions(retrieval_shortlist=0, whitening="pca", whitening_shrinkage=1.0)
    RetrievalIndex.of(database, stronger, None, "cpu")
    database.path.write_bytes(b"other records")  # a rebuilt database
    RetrievalIndex.of(database, options, None, "cpu")
    assert fits == [0.3, 1.0, 0.3]
