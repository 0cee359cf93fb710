"""A cheap local re-ranking of a retrieval shortlist, before the expensive matching.

The global descriptor alone ranks a query's place among thousands of keyframes poorly: as a map
grows, look-alike keyframes elsewhere push the right ones out of the few that are matched. With
``LocalizerOptions.retrieval_shortlist`` = K, the K keyframes most similar by global descriptor
are re-ranked by a local score, and the best ``num_candidates`` of them go to the sparse-to-dense
matching and PnP (``rerank``).

The score of a keyframe is how well the query explains its points: the mean, over up to
``SHORTLIST_POINTS`` of its points (evenly spaced through its point list), of each point's best
cosine with a query hypercolumn cell, both centred by the query map's mean hypercolumn (as the
matching's ``center_hypercolumns``) and projected to ``SHORTLIST_DIMS`` dimensions by a fixed
random orthonormal projection (its inner products keep the full ones' order on average). A
keyframe of the place has most of its points in the query; a look-alike elsewhere has the same
kind of texture but not the same things. The shortlist is ordered by the sum of each keyframe's
rank by that score and its rank by the descriptor (:func:`fused_order`): on
``benchmarks/bench_scale.py``'s city of 5,000 keyframes and on ``benchmarks/bench_suite.py``'s
streets, the score alone ranks better by day and at dusk, the descriptor alone better on the
hard suite's night queries, and the sum keeps most of both (docs/results.md §5, §6). A compact
database's rows (coordinates in its basis) are projected through that basis. A keyframe without
points scores last.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import pickle
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from .database import MapDatabase

logger = logging.getLogger(__name__)

#: The shortlist index of each open database (dropped with it): the localizers that share a
#: database (``Localizer.with_options``) share its index.
_INDEXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

#: Points per keyframe and dimensions of the projected hypercolumns the score compares, and the
#: most query cells it compares them with (:func:`query_cells`).
SHORTLIST_POINTS = 256
SHORTLIST_DIMS = 32
SHORTLIST_CELLS = 4800


def kept_beside(
    database: Path, suffix: str, key: list, compute: Callable[[], dict], what: str
) -> dict:
    """Tensors derived from a database file, kept beside it (``<database><suffix>``): read back
    while the file's size and time and ``key`` are those they were computed for, else
    ``compute()``d and written there (a warning naming ``what`` when the folder is not
    writable). The file is written whole under another name and then renamed, so that the ranks
    of a distributed run that compute it at once never read a part of it; one that cannot be
    read is computed again."""
    stat, path = database.stat(), Path(f"{database}{suffix}")
    full_key = [stat.st_size, stat.st_mtime_ns, *key]
    if path.is_file():
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except (RuntimeError, EOFError, pickle.UnpicklingError) as err:
            logger.warning("%s: %s unreadable (%s), computed again", path, what, err)
            saved = {}
        if saved.get("key") == full_key:
            return saved
    values = compute()
    partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
    try:
        torch.save({"key": full_key, **values}, partial)
        os.replace(partial, path)
    except OSError as err:
        logger.warning("%s not kept beside the database (%s)", what, err)
        partial.unlink(missing_ok=True)
    return values


@functools.lru_cache(maxsize=4)
def projection(channels: int, dims: int = SHORTLIST_DIMS) -> torch.Tensor:
    """A fixed random orthonormal projection ``(channels, min(dims, channels))`` (seeded: the
    same in every process), float32 on the CPU."""
    generator = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(channels, min(dims, channels), generator=generator))
    return q


def best_similarity(points: torch.Tensor, cells: torch.Tensor) -> float:
    """The mean over ``points (P, d)`` of their best cosine with ``cells (M, d)``, both
    L2-normalised; -inf without points."""
    if len(points) == 0:
        return -math.inf
    return float((points @ cells.T).max(dim=1).values.mean())


class ShortlistIndex:
    """The projected rows the score reads, of every keyframe of a database, held in memory
    (``SHORTLIST_POINTS`` x ``SHORTLIST_DIMS`` float16 per keyframe, 16 KB): the shortlist then
    reads no keyframe record. Built by reading each keyframe once, when the map is attached, and
    kept beside the database file (``<database>.shortlist.pt``, rebuilt when the file's size or time
    changes).

    Attributes:
        rows: ``(M, P, d)`` float16 rows projected (not centred) by :func:`projection`, zero
            beyond a keyframe's ``counts``; counts: ``(M,)`` rows per keyframe.
    """

    def __init__(self, rows: torch.Tensor, counts: torch.Tensor):
        self.rows, self.counts = rows, counts

    @classmethod
    def of(cls, database: MapDatabase, progress: bool = False) -> ShortlistIndex:
        """The index of ``database``: the one made for it already, else read from beside its
        file when current, else built (with a progress bar when ``progress``; written there
        when the folder is writable)."""
        if database in _INDEXES:
            return _INDEXES[database]

        def build() -> dict:
            index = cls.build(database, progress)
            return {"rows": index.rows, "counts": index.counts}

        saved = kept_beside(
            Path(database.path), ".shortlist.pt", [SHORTLIST_POINTS, SHORTLIST_DIMS], build,
            "shortlist index",
        )  # fmt: skip
        _INDEXES[database] = cls(saved["rows"], saved["counts"])
        return _INDEXES[database]

    @classmethod
    def build(
        cls, database: MapDatabase, progress: bool = False, dtype: torch.dtype = torch.float16
    ) -> ShortlistIndex:
        """Read every keyframe once; its evenly spaced rows, projected, in ``dtype`` (float32:
        the scores without the index's rounding)."""
        basis = getattr(database, "basis", None)
        rows, counts = [], []
        bar = tqdm(range(len(database)), desc="shortlist index", unit="keyframe",
                   disable=not progress)  # fmt: skip
        for index in bar:
            picked = _picked(database.keyframe(index).hypercolumn).float().cpu()
            if basis is not None:  # compact storage: coordinates in the basis (C, d)
                picked = picked @ basis.T.float().cpu()
            project = projection(picked.shape[1])
            projected = torch.zeros(SHORTLIST_POINTS, project.shape[1])
            if len(picked):
                projected[: len(picked)] = picked @ project
            rows.append(projected.to(dtype))
            counts.append(len(picked))
        return cls(torch.stack(rows), torch.tensor(counts))

    def rerank(self, keyframes: Sequence[int], hypercolumn: torch.Tensor) -> list[int]:
        """``keyframes`` (descriptor order) re-ranked with their scores against the query's
        ``(C, h, w)`` hypercolumn: :func:`fused_order`."""
        return fused_order(keyframes, self.scores(keyframes, hypercolumn))

    def scores(
        self,
        keyframes: Sequence[int],
        hypercolumn: torch.Tensor,
        score: Callable[[torch.Tensor, torch.Tensor], float] = best_similarity,
    ) -> list[float]:
        """The score of each of ``keyframes`` (module docstring) against the query's ``(C, h,
        w)`` hypercolumn: ``score(points, cells)`` of the projected, centred and normalised rows
        and cells (:func:`best_similarity`, another for a comparison)."""
        cells, shift = query_cells(hypercolumn.cpu(), projection(hypercolumn.shape[0]))
        scores = []
        for index in keyframes:
            count = int(self.counts[index])
            points = F.normalize(self.rows[index, :count].float() - shift, dim=1)
            scores.append(score(points, cells))
        return scores


def query_cells(
    hypercolumn: torch.Tensor, project: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The query's cells the score compares, from its ``(C, h, w)`` hypercolumn and a ``(C, d)``
    projection: average-pooled by the smallest integer factor that leaves at most
    ``SHORTLIST_CELLS`` (the score's cost grows with them; 80 x 60 cells at 320 x 240 pixels are
    kept whole), centred by the mean hypercolumn, projected and L2-normalised, ``(M, d)``; and
    that projected mean, ``(d,)``, the shift of the keyframe rows."""
    x = hypercolumn.float()
    shift = x.mean(dim=(1, 2)) @ project
    factor = math.ceil(math.sqrt(x.shape[1] * x.shape[2] / SHORTLIST_CELLS))
    if factor > 1:
        x = F.avg_pool2d(x[None], factor)[0]
    cells = x.reshape(x.shape[0], -1).T
    return F.normalize(cells @ project - shift, dim=1), shift


def _picked(rows: torch.Tensor) -> torch.Tensor:
    """At most ``SHORTLIST_POINTS`` of ``rows (N, C)``, evenly spaced."""
    if len(rows) <= SHORTLIST_POINTS:
        return rows
    pick = torch.linspace(0, len(rows) - 1, SHORTLIST_POINTS).round().long()
    return rows[pick.to(rows.device)]


def best_first(keyframes: Sequence[int], scores: Sequence[float]) -> list[int]:
    """``keyframes`` by decreasing score, ties in the given order."""
    order = sorted(range(len(keyframes)), key=lambda i: -scores[i])
    return [keyframes[i] for i in order]


def fused_order(keyframes: Sequence[int], scores: Sequence[float]) -> list[int]:
    """``keyframes`` (in descriptor order) by the sum of their two ranks, the descriptor's and
    their ``scores``' (best first: rank 0), ties in the descriptor order. Neither ranking alone
    decides: where the local score misleads (a query with another focal length at night), the
    descriptor's rank holds the place back, and the other way round."""
    by_score = best_first(range(len(keyframes)), scores)
    rank = {i: r for r, i in enumerate(by_score)}
    return [keyframes[i] for i in sorted(range(len(keyframes)), key=lambda i: i + rank[i])]
