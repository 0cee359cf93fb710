"""A cheap local re-ranking of a retrieval shortlist, before the expensive matching.

The global descriptor alone ranks a query's place among thousands of keyframes poorly: as a map
grows, look-alike keyframes elsewhere push the right ones out of the few that are matched. With
``LocalizerOptions.retrieval_shortlist`` = K, the K keyframes most similar by global descriptor
are re-ranked by a local score, and the best ``num_candidates`` of them go to the sparse-to-dense
matching and PnP (``rerank``).

The score of a keyframe is the number of mutual nearest neighbours between up to
``SHORTLIST_POINTS`` of its points (evenly spaced through its point list) and the query's
hypercolumn cells, both centred by the query map's mean hypercolumn (as the matching's
``center_hypercolumns``) and projected to ``SHORTLIST_DIMS`` dimensions by a fixed random
orthonormal projection (its inner products keep the full ones' order on average), compared by
cosine. A compact database's rows (coordinates in its basis) are projected through that basis.
Ties keep the descriptor order.
"""

from __future__ import annotations

import functools
import logging
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F

from .database import MapDatabase

logger = logging.getLogger(__name__)

#: The shortlist index of each open database (dropped with it).
_INDEXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

#: Points per keyframe and dimensions of the projected hypercolumns the score compares.
SHORTLIST_POINTS = 256
SHORTLIST_DIMS = 32


def kept_beside(
    database: Path, suffix: str, key: list, compute: Callable[[], dict], what: str
) -> dict:
    """Tensors derived from a database file, kept beside it (``<database><suffix>``): read back
    while the file's size and time and ``key`` are those they were computed for, else
    ``compute()``d and written there (a warning naming ``what`` when the folder is not
    writable)."""
    stat, path = database.stat(), Path(f"{database}{suffix}")
    full_key = [stat.st_size, stat.st_mtime_ns, *key]
    if path.is_file():
        saved = torch.load(path, map_location="cpu", weights_only=True)
        if saved.get("key") == full_key:
            return saved
    values = compute()
    try:
        torch.save({"key": full_key, **values}, path)
    except OSError as err:
        logger.warning("%s not kept beside the database (%s)", what, err)
    return values


@functools.lru_cache(maxsize=4)
def projection(channels: int, dims: int = SHORTLIST_DIMS) -> torch.Tensor:
    """A fixed random orthonormal projection ``(channels, dims)`` (seeded: the same in every
    process), float32 on the CPU."""
    generator = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(channels, dims, generator=generator))
    return q


def mutual_neighbours(points: torch.Tensor, cells: torch.Tensor) -> int:
    """Mutual nearest neighbours by cosine between ``points (P, d)`` and ``cells (M, d)``, both
    L2-normalised."""
    similarity = points @ cells.T
    nearest_cell = similarity.argmax(dim=1)
    nearest_point = similarity.argmax(dim=0)
    return int((nearest_point[nearest_cell] == torch.arange(len(points))).sum())


class ShortlistIndex:
    """The projected rows the score reads, of every keyframe of a database, held in memory
    (``SHORTLIST_POINTS`` x ``SHORTLIST_DIMS`` float16 per keyframe, 16 KB): the shortlist then
    reads no keyframe record. Built on first use by reading each keyframe once, and kept beside
    the database file (``<database>.shortlist.pt``, rebuilt when the file's size or time
    changes).

    Attributes:
        rows: ``(M, P, d)`` float16 rows projected (not centred) by :func:`projection`, zero
            beyond a keyframe's ``counts``; counts: ``(M,)`` rows per keyframe.
    """

    def __init__(self, rows: torch.Tensor, counts: torch.Tensor):
        self.rows, self.counts = rows, counts

    @classmethod
    def of(cls, database: MapDatabase) -> ShortlistIndex:
        """The index of ``database``: read from beside its file when current, else built (and
        written there when the folder is writable)."""

        def build() -> dict:
            index = cls.build(database)
            return {"rows": index.rows, "counts": index.counts}

        saved = kept_beside(
            Path(database.path), ".shortlist.pt", [SHORTLIST_POINTS, SHORTLIST_DIMS], build,
            "shortlist index",
        )  # fmt: skip
        return cls(saved["rows"], saved["counts"])

    @classmethod
    def build(cls, database: MapDatabase) -> ShortlistIndex:
        """Read every keyframe once; its evenly spaced rows, projected."""
        basis = getattr(database, "basis", None)
        rows, counts = [], []
        for index in range(len(database)):
            picked = _picked(database.keyframe(index).hypercolumn).float().cpu()
            if basis is not None:  # compact storage: coordinates in the basis (C, d)
                picked = picked @ basis.T.float().cpu()
            projected = torch.zeros(SHORTLIST_POINTS, SHORTLIST_DIMS)
            if len(picked):
                projected[: len(picked)] = picked @ projection(picked.shape[1])
            rows.append(projected.half())
            counts.append(len(picked))
        return cls(torch.stack(rows), torch.tensor(counts))

    def scores(self, keyframes: Sequence[int], hypercolumn: torch.Tensor) -> list[int]:
        """:func:`local_scores` from the index."""
        channels = hypercolumn.shape[0]
        project = projection(channels)
        cells = hypercolumn.float().cpu().reshape(channels, -1).T
        shift = cells.mean(dim=0) @ project
        cells = F.normalize(cells @ project - shift, dim=1)
        scores = []
        for index in keyframes:
            count = int(self.counts[index])
            points = F.normalize(self.rows[index, :count].float() - shift, dim=1)
            scores.append(mutual_neighbours(points, cells) if count else 0)
        return scores


def _picked(rows: torch.Tensor) -> torch.Tensor:
    """At most ``SHORTLIST_POINTS`` of ``rows (N, C)``, evenly spaced."""
    if len(rows) <= SHORTLIST_POINTS:
        return rows
    pick = torch.linspace(0, len(rows) - 1, SHORTLIST_POINTS).round().long()
    return rows[pick.to(rows.device)]


def local_scores(
    database: MapDatabase, keyframes: Sequence[int], hypercolumn: torch.Tensor
) -> list[int]:
    """The score of each of ``keyframes`` (module docstring) against the query's ``(C, h, w)``
    hypercolumn."""
    channels = hypercolumn.shape[0]
    project = projection(channels).to(hypercolumn.device)
    cells = hypercolumn.float().reshape(channels, -1).T
    shift = cells.mean(dim=0) @ project
    cells = F.normalize(cells @ project - shift, dim=1)
    # a compact database stores coordinates in its basis (C, d): rows (N, d) mean rows @ basis.T
    basis = getattr(database, "basis", None)
    project_rows = project if basis is None else basis.T.float() @ project
    scores = []
    for index in keyframes:
        rows = _picked(database.keyframe(index).hypercolumn)
        if len(rows) == 0:
            scores.append(0)
            continue
        points = F.normalize(rows.float() @ project_rows - shift, dim=1)
        scores.append(mutual_neighbours(points, cells))
    return scores


def rerank_shortlist(
    database: MapDatabase, keyframes: Sequence[int], hypercolumn: torch.Tensor
) -> list[int]:
    """``keyframes`` (descriptor order) ordered by their local scores from the database's
    :class:`ShortlistIndex` (built once, held while the database is): :func:`best_first`."""
    if database not in _INDEXES:
        _INDEXES[database] = ShortlistIndex.of(database)
    return best_first(keyframes, _INDEXES[database].scores(keyframes, hypercolumn))


def best_first(keyframes: Sequence[int], scores: Sequence[float]) -> list[int]:
    """``keyframes`` by decreasing score, ties in the given order."""
    order = sorted(range(len(keyframes)), key=lambda i: -scores[i])
    return [keyframes[i] for i in order]
