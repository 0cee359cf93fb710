"""Re-ranking of the retrieved keyframes: their points matched into the query in one batched
product (``matching``), each match at the pixel of ``LocalizerOptions.match_pixel``
(``features.match_pixels``) and in the order of ``LocalizerOptions.match_order``
(:func:`reference_order`), then PnP + RANSAC per keyframe with the backend of
``LocalizerOptions.pnp_backend`` (``pnp``), side by side on threads."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from dran_lightning.geometry import Camera

from .database import MapDatabase
from .features import match_pixels
from .matching import best_per_cell, match_sparse_to_dense
from .options import LocalizerOptions
from .pnp import PNP_BACKENDS, PnPResult

#: The image size (longer side, pixels) at which a scaled ``LocalizerOptions.pnp_max_error``
#: holds.
PNP_REFERENCE_SIZE = 1024


@dataclass(frozen=True)
class Candidate:
    """One re-ranked keyframe: its matches, query pixels ``p2d (M, 2)`` and world points
    ``p3d (M, 3)`` (CPU), and the PnP on them."""

    keyframe: int
    p2d: torch.Tensor
    p3d: torch.Tensor
    pnp: PnPResult


@dataclass(frozen=True)
class Reranking:
    """The candidates in retrieval order and the seconds of their matching and PnP."""

    candidates: tuple[Candidate, ...]
    seconds_matching: float
    seconds_pnp: float

    def ranked(self) -> list[Candidate]:
        """The candidates that passed PnP, most inliers first (retrieval order on ties)."""
        successes = [c for c in self.candidates if c.pnp.success]
        return sorted(successes, key=lambda c: -c.pnp.num_inliers)


def pnp_threshold(options: LocalizerOptions, camera: Camera) -> float:
    """The RANSAC inlier threshold in pixels of ``camera``'s image: ``pnp_max_error``, scaled
    from 1024 px to the image's longer side when ``pnp_scale_error``."""
    if not options.pnp_scale_error:
        return options.pnp_max_error
    return options.pnp_max_error * float(camera.size.max()) / PNP_REFERENCE_SIZE


def reference_order(
    observed: Sequence[torch.Tensor], kept: Sequence[torch.Tensor]
) -> list[torch.Tensor]:
    """The reference's order of the candidates' points (docs/reference.md §4.1, 4.2 step 8).

    The reference collects the points of all candidates in one dictionary, candidate after
    candidate in retrieval order and each image's points in the order of its 2D points, and
    then lists each candidate's points in the dictionary's order: by first appearance over all
    candidates, counting the points an image observes but does not match (invalid in its maps).

    Args:
        observed: per candidate, ``(P_i,)`` int64 ids of every point it observes, in the order
            of its 2D points (``MapDatabase.observed_in_keypoint_order``).
        kept: per candidate, ``(N_i,)`` int64 ids of the points it matches (some of its
            ``observed``), in any order.

    Returns:
        Per candidate, the ``(N_i,)`` permutation of ``kept`` into the reference's order.

    Raises:
        ValueError: a kept point that its candidate does not observe.
    """
    ids = torch.cat([i.to(torch.int64) for i in observed])
    unique, inverse = torch.unique(ids, return_inverse=True)
    first = torch.full((len(unique),), len(ids), dtype=torch.int64)
    first = first.scatter_reduce(0, inverse, torch.arange(len(ids)), "amin")
    orders = []
    for candidate, (seen, points) in enumerate(zip(observed, kept)):
        points = points.to(torch.int64)
        if not bool(torch.isin(points, seen.to(torch.int64)).all()):
            raise ValueError(
                f"candidate {candidate} keeps points that it does not observe: the map database "
                "does not belong to this COLMAP model"
            )
        orders.append(torch.argsort(first[torch.searchsorted(unique, points)], stable=True))
    return orders


def _reference_orders(database, cached, picks, keyframes) -> list[torch.Tensor]:
    """:func:`reference_order` of the cached keyframes' points (``picks`` of them)."""
    kept = []
    for keyframe, pick in zip(cached, picks):
        if keyframe.point_index is None:
            raise ValueError(
                "match_order 'reference' needs the point ids of the map database's keyframes "
                "(Keyframe.point_index); this database gives none"
            )
        ids = keyframe.point_index.cpu()
        kept.append(ids if pick is None else ids[torch.as_tensor(pick)])
    return reference_order([database.observed_in_keypoint_order(i) for i in keyframes], kept)


def candidate_matches(
    database: MapDatabase,
    keyframes: Sequence[int],
    hypercolumn: torch.Tensor,
    camera: Camera,
    options: LocalizerOptions,
    subset: Callable[[int], np.ndarray] | None = None,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per keyframe, the ratio-test matches of its points (``subset`` of them, e.g. light mode)
    in the ``(C, h, w)`` query hypercolumn of the image of ``camera``: ``(p2d (M, 2), p3d (M,
    3))`` on the CPU, one match per query cell when ``options.unique_cells``, in the order of
    ``options.match_order`` (:func:`reference_order` for "reference"). All keyframes share one
    batched product."""
    cached = [database.keyframe(i) for i in keyframes]
    picks = [subset(len(kf.p3d)) if subset else None for kf in cached]
    # without a subset every point is taken: no indexed copy of the hypercolumns
    ref = torch.cat(
        [kf.hypercolumn if s is None else kf.hypercolumn[s] for kf, s in zip(cached, picks)]
    )
    matches = match_sparse_to_dense(
        ref[None],
        hypercolumn,
        factor=options.ratio_factor,
        ratio=options.ratio,
        max_chunk_bytes=options.match_chunk_bytes,
        center=options.center_hypercolumns,
        compute_dtype=options.torch_dtype,
        screen="none" if options.torch_dtype else options.match_screen,
        basis=database.basis,  # a compact database's points: matched in its subspace
    )
    valid_all, cells_all, scores_all = (
        x[0].cpu() for x in (matches.valid, matches.cell, matches.score)
    )
    width, height = (round(v) for v in camera.size.tolist())
    p2d_all = match_pixels(cells_all, hypercolumn.shape[-2:], (height, width), options.match_pixel)
    if options.match_order == "reference":
        orders = _reference_orders(database, cached, picks, keyframes)
    else:
        orders = [
            torch.arange(len(kf.p3d) if s is None else len(s)) for kf, s in zip(cached, picks)
        ]
    out, start = [], 0
    for kf, pick, order in zip(cached, picks, orders):
        p3d = (kf.p3d.cpu() if pick is None else kf.p3d[pick].cpu())[order]
        index = start + order
        valid, cells, p2d = valid_all[index], cells_all[index], p2d_all[index]
        if options.unique_cells:
            index_valid = valid.nonzero().squeeze(1)
            keep = best_per_cell(cells[valid], scores_all[index][valid])
            valid[index_valid[~keep]] = False
        out.append((p2d[valid], p3d[valid]))
        start += len(order)
    return out


def rerank(
    keyframes: Sequence[int],
    matches: Sequence[tuple[torch.Tensor, torch.Tensor]],
    camera: Camera,
    options: LocalizerOptions,
    seconds_matching: float = 0.0,
) -> Reranking:
    """PnP per keyframe on its ``matches`` (:func:`candidate_matches`) in the image of
    ``camera``; ``seconds_matching``: what the matching took, kept in the result."""
    tic = time.perf_counter()
    max_error = pnp_threshold(options, camera)
    estimate = PNP_BACKENDS[options.pnp_backend]

    def solve(problem):
        return estimate(
            *problem,
            camera,
            max_error=max_error,
            min_matches=options.pnp_min_matches,
            min_inliers=options.pnp_min_inliers,
            min_inlier_ratio=options.pnp_min_inlier_ratio,
        )

    # pycolmap and OpenCV release the GIL: the keyframes' RANSACs run side by side (seeded or
    # deterministic: the same results as one after the other)
    with ThreadPoolExecutor(max(1, min(len(matches), torch.get_num_threads()))) as pool:
        results = list(pool.map(solve, matches))
    candidates = tuple(
        Candidate(i, *problem, result) for i, problem, result in zip(keyframes, matches, results)
    )
    return Reranking(candidates, seconds_matching, time.perf_counter() - tic)
