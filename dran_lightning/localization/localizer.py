"""The localization pipeline: retrieval, sparse-to-dense re-ranking + PnP, feature-metric LM.

Per query (docs/reference.md §4 and 8.3, with the database cache of ``database``):

1. one forward pass of the network (global descriptor, at one or three scales as the database's,
   hypercolumn, 3 feature levels) on the image resized as the database's keyframes;
2. retrieval of the top-K keyframes by descriptor dot product (optionally whitened: PCA learned
   on the database descriptors, or a cirtorch ``Lw`` file), the first ``retrieval_shortlist`` of
   them re-ranked by a local score of their points in the query (``retrieval``);
3. the points of the top-N candidates matched against the query hypercolumn in one batched
   product with the ratio test (``matching``);
4. PnP + RANSAC per candidate (``pnp``: pycolmap with the threshold scaled from 12 px at 1024 px
   to the query resolution, or the reference's OpenCV); the candidate with most inliers wins
   (first on ties, candidates in retrieval order);
5. coarse-to-fine feature-metric LM from the PnP pose against the winner's cached features (or
   the ``refine_candidates`` best candidates'); without a PnP success, from the top-1 keyframe's
   pose against the first ``fallback_candidates`` candidates' features (the reference's
   fallback: all of them).

Modes (the paper's Table II): ``full`` (R+P+A), ``R+A`` (refine the top-1 keyframe's pose with
its features, no PnP), ``R+P`` (PnP only) and ``light`` (light hypercolumns, 512 points per
candidate, the two finest levels; needs a database built with ``hypercolumn="light"``).
Every query returns a :class:`QueryResult` with a pose and a status; nothing raises mid-list.
The mode is read once as a :class:`~.stages.ModePlan` (``Localizer.plan``).

This module constructs the localizer, attaches a map and runs the queries in batches; the values
between the stages are in ``stages``, the map's retrieval (whitening, filter, ranking) in
``retrieval_index``, the keyframes' geometry and a prior's candidates in ``map_geometry``, and the
verdict on a query's outcome (its :class:`QueryResult`) in ``verdict``.

Options: :class:`LocalizerOptions` and the database's :class:`DatabaseOptions`; a preset
(``options.PRESETS``: ``ours``, ``reference`` and ``reference-{cmu,aachen,robotcar}``) sets both,
e.g. ``Localizer.from_checkpoint(path, preset="reference-cmu")``. The LM's border pad is
``LocalizerOptions.pad``, else the checkpoint's recorded localization settings, else its
training pad; the LM optimizers and the database use the same one.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dran_lightning import hardware
from dran_lightning.geometry import Camera, Pose
from dran_lightning.io.checkpoint import (
    LocalizationSettings,
    load_dran,
    read_localization_settings,
)
from dran_lightning.io.images import read_image
from dran_lightning.io.lists import QueryEntry
from dran_lightning.io.whitening_file import read_whitening_file
from dran_lightning.models import whitening_from_lw
from dran_lightning.optim import FixedDamping

from .database import DatabaseOptions, MapDatabase, descriptor_scales
from .features import prepare_image, run_network
from .map_geometry import MapGeometry
from .options import LocalizerOptions, Mode, resolve_options
from .refine import Refinement, refine_pose
from .rerank import Candidate, Reranking, candidate_matches
from .rerank import rerank as rerank_candidates
from .results import QueryResult, QueryStatus
from .retrieval_index import RetrievalIndex
from .stages import (
    NO_RETRIEVAL,
    Evidence,
    ModePlan,
    PreparedQuery,
    QueryMaps,
    Retrieval,
    Start,
    listed_prior,
)
from .verdict import Outcome, StageSeconds, verdict

logger = logging.getLogger(__name__)


def synchronize(device: torch.device) -> None:
    """Wait for the work queued on a CUDA ``device``, so that a stage's seconds are its own."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


#: Images whose pixels vary less than this (in [0, 1] units) in every channel are blank.
MIN_IMAGE_STD = 0.5 / 255


def blank_image_problem(image: torch.Tensor) -> str | None:
    """Why ``image`` ``(C, H, W)`` is blank, None when it is not: a pixel that is not a finite
    number, or every channel's standard deviation over the image below ``MIN_IMAGE_STD`` (one
    colour, whatever the colour: the spread is measured per channel, not across channels)."""
    finite = torch.isfinite(image)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        return f"the image is blank: {bad} of {finite.numel()} pixel values are NaN or infinite"
    spread = float(image.flatten(1).std(dim=1).max())
    if spread < MIN_IMAGE_STD:
        return f"the image is blank (largest per-channel pixel standard deviation {spread:.2g})"
    return None


class Localizer:
    """Localize query images in a map with a DRAN model.

    Args:
        model: a :class:`~dran_lightning.models.DRAN` (network + per-level LM optimizers).
        options: :class:`LocalizerOptions`.
        device: where everything runs.
        localization: the checkpoint's recorded localization settings (their pad is the LM's
            when ``options.pad`` is None), None when it records none.
        database_options: :class:`DatabaseOptions` fields :meth:`load_map` uses unless told
            otherwise (a preset's).

    Example::

        loc = Localizer.from_checkpoint(None, device="cpu", mode="full")
        loc.load_map("sfm/", "images/")
        results = loc.localize_list(read_query_list("queries.txt"), "images/")
    """

    def __init__(
        self,
        model,
        options: LocalizerOptions | None = None,
        device="cpu",
        localization: LocalizationSettings | None = None,
        database_options: dict[str, Any] | None = None,
    ):
        self.device = torch.device(device)
        self.allocator = hardware.allocator_summary()  # the entry point's choice, for the summary
        options = options or LocalizerOptions()  # bfloat16 only where it is native
        dtype = hardware.compute_dtype(options.compute_dtype, self.device)
        self.options = replace(options, compute_dtype=dtype)
        self.plan = ModePlan.of(self.options.mode)
        self.model = model.eval().to(self.device)
        self.localization = localization
        self.default_database_options = dict(database_options or {})
        if self.options.pad is not None:
            self.pad = self.options.pad
        else:
            self.pad = localization.pad if localization is not None else int(model.pad)
        # Own copies of the (tiny) per-level optimizers, so that options never leak between
        # localizers sharing a model.
        self.optimizers = copy.deepcopy(self.model.optimizer)
        for optimizer in self.optimizers:
            optimizer.num_iters = self.options.lm_iters
            optimizer.pad = self.pad
            if self.options.lm_damping is not None:
                optimizer.dampingnet = FixedDamping(self.options.lm_damping)
        self.database: MapDatabase | None = None
        self.geometry: MapGeometry | None = None
        self.images_root: Path | None = None
        self.retrieval_index: RetrievalIndex | None = None
        # an Lw file is read now: a missing or bad file fails before any map is built
        self._lw_file = None
        if self.options.whitening == "file":
            self._lw_file = whitening_from_lw(*read_whitening_file(self.options.whitening_file))

    @classmethod
    def from_checkpoint(
        cls, path: str | Path | None = None, device="cpu", preset: str = "ours", **options
    ) -> Localizer:
        """Load a checkpoint of ours (``dran import-weights`` / training); None = embedded default.

        Args:
            path: the checkpoint; its recorded localization settings are used (see the class),
                and the localizer options it records (``options.checkpoint_options``) replace
                the defaults (``options.resolve_options``: checkpoint < preset < options).
            device: where everything runs.
            preset: a name of ``options.PRESETS`` (e.g. "reference-cmu"): its option values
                (over the checkpoint's).
            options: :class:`LocalizerOptions` and :class:`DatabaseOptions` fields (over the
                preset's and the checkpoint's, even when equal to a default), e.g.
                ``lm_iters=30`` or ``whitening_file=...``.
        """
        resolved = resolve_options(path, preset, options)
        return cls(
            load_dran(path), resolved.localizer, device, read_localization_settings(path),
            resolved.database,
        )  # fmt: skip

    def database_options(self, **overrides) -> DatabaseOptions:
        """The :class:`DatabaseOptions` matching this localizer (hypercolumn kind, LM pad, the
        defaults it was given), with ``overrides``."""
        values = {
            "hypercolumn": self.options.hypercolumn,
            "pad": self.pad,
            **self.default_database_options,
            **overrides,
        }
        return DatabaseOptions(**values)

    def load_map(
        self,
        sfm: str | Path,
        images: str | Path,
        database: str | Path | None = None,
        rebuild: bool = False,
        progress: bool = True,
        **database_options,
    ) -> MapDatabase:
        """Open (building if needed) the map database of a COLMAP model.

        Args:
            sfm: COLMAP model directory; images: the image root.
            database: cache file; default ``MapDatabase.default_path(sfm, images, kind)``.
            rebuild: rebuild a cache made with other weights instead of failing.
            database_options: :class:`DatabaseOptions` overrides (e.g. ``resize_max``, ``half``).
        """
        path, arguments = self._map_build(
            sfm, images, database, rebuild, progress, database_options
        )
        self.database = MapDatabase.build(path, **arguments)
        if self.database.options.hypercolumn != self.options.hypercolumn:
            raise ValueError(
                f"mode {self.options.mode!r} needs a {self.options.hypercolumn} hypercolumn "
                f"database, {path} has {self.database.options.hypercolumn}"
            )
        self._attach(self.database, images, progress)
        return self.database

    def build_map_share(
        self,
        sfm: str | Path,
        images: str | Path,
        database: str | Path | None = None,
        rank: int = 0,
        world_size: int = 1,
        rebuild: bool = False,
        progress: bool = True,
        **database_options,
    ) -> None:
        """Rank ``rank`` of ``world_size`` processes computes its share of the map database
        that :meth:`load_map` with these arguments opens (``MapDatabase.build_share``); once
        every rank has, ``load_map`` in one process merges the shares. Arguments as
        :meth:`load_map`."""
        path, arguments = self._map_build(
            sfm, images, database, rebuild, progress, database_options
        )
        MapDatabase.build_share(path, rank=rank, world_size=world_size, **arguments)

    def _map_build(self, sfm, images, database, rebuild, progress, overrides) -> tuple[Path, dict]:
        """The database path and the other arguments of ``MapDatabase.build`` / ``build_share``."""
        options = self.database_options(**overrides)
        path = Path(database or MapDatabase.default_path(sfm, images, options.hypercolumn))
        return path, {
            "sfm": sfm, "images": images, "net": self.model.extractor, "options": options,
            "rebuild": rebuild, "device": self.device, "compute_dtype": self.options.torch_dtype,
            "progress": progress,
        }  # fmt: skip

    def _attach(self, database: MapDatabase, images: str | Path, progress: bool = False) -> None:
        """Use ``database`` (with its image root) and derive what queries read of it: its
        :class:`RetrievalIndex` under these options (a progress bar where it builds the
        shortlist index and ``progress``), name -> index, the keyframes' :class:`MapGeometry`."""
        self.database, self.images_root = database, Path(images)
        self.retrieval_index = RetrievalIndex.of(
            database, self.options, self._lw_file, self.device, progress
        )
        self._keyframe_index = {name: i for i, name in enumerate(database.names)}
        self.geometry = MapGeometry.of(database)

    def _require_map(self) -> MapDatabase:
        if self.database is None:
            raise RuntimeError("no map loaded: call Localizer.load_map(sfm, images) first")
        return self.database

    def _prepare(
        self,
        entry: QueryEntry,
        image_root: Path,
        candidates: Mapping[str, Sequence[str]] | None,
        priors: Mapping[str, Pose] | None,
    ) -> PreparedQuery | QueryResult:
        """Read and prepare one query of a list; a failure result when it cannot be."""
        tic = time.perf_counter()
        try:
            prior = listed_prior(priors, entry.name)
            listed = None if candidates is None else candidates.get(entry.name, ())
            hints = self._hints(listed, prior)
            image = read_image(image_root / entry.name)
            tensor, camera = self._prepare_image(image, entry.camera())
        except (FileNotFoundError, ValueError) as err:
            logger.warning("query %s failed: %s", entry.name, err)
            return QueryResult.failure(entry.name, str(err))
        return PreparedQuery(entry.name, tensor, camera, time.perf_counter() - tic, *hints)

    def _prepare_image(self, image: np.ndarray, camera: Camera) -> tuple[torch.Tensor, Camera]:
        """``features.prepare_image`` at the database's size and resize mode; a blank image (no
        texture at all: one colour, or pixels that are not numbers) is refused, since any pose
        found for it would be a guess."""
        options = self.database.options
        tensor, camera = prepare_image(image, camera, options.resize_max, options.resize)
        problem = blank_image_problem(tensor)
        if problem is not None:
            raise ValueError(problem)
        return tensor, camera

    def _hints(
        self, candidates: Sequence[str] | None, prior: Pose | None
    ) -> tuple[tuple[int, ...] | None, Pose | None]:
        """Keyframe indices of candidate names (None: retrieve), and the prior."""
        if candidates is None:
            return None, prior
        if not candidates:
            raise ValueError("no candidate keyframes given for this query")
        unknown = [c for c in candidates if c not in self._keyframe_index]
        if unknown:
            raise ValueError(f"candidate keyframes not in the map: {', '.join(unknown[:5])}")
        return tuple(self._keyframe_index[c] for c in candidates), prior

    def iter_localize(
        self,
        entries: Sequence[QueryEntry],
        image_root: str | Path,
        batch_size: int = 1,
        progress: bool = False,
        return_details: bool = False,
        candidates: Mapping[str, Sequence[str]] | None = None,
        priors: Mapping[str, Pose] | None = None,
    ) -> Iterator[QueryResult]:
        """Localize every entry of a query list, yielding each result as soon as it exists (in
        list order); unreadable images and bad cameras are reported failed.

        Args:
            entries: the queries; image_root: the root their names are relative to.
            batch_size: queries per forward pass.
            progress: show a tqdm bar.
            return_details: attach :class:`QueryDetails` to every result.
            candidates: per query name, keyframe names to re-rank instead of our retrieval
                (e.g. an hloc pairs file); a query missing from it is failed.
            priors: per query name, a world-to-query prior pose (see :meth:`localize`); a
                query missing from it is failed.
        """

        def localize(query: PreparedQuery, maps: QueryMaps, seconds: float) -> QueryResult:
            return self._localize_safely(query, maps, seconds, return_details)

        yield from self._iter_queries(
            entries, image_root, batch_size, progress, candidates, priors, localize
        )

    def localize_list(self, entries: Sequence[QueryEntry], *args, **kwargs) -> list[QueryResult]:
        """:meth:`iter_localize` (same arguments) as a list."""
        return list(self.iter_localize(entries, *args, **kwargs))

    def localize_modes(
        self,
        entries: Sequence[QueryEntry],
        image_root: str | Path,
        modes: Sequence[Mode],
        batch_size: int = 1,
        progress: bool = False,
        details: Collection[str] = (),
    ) -> dict[str, list[QueryResult]]:
        """Per mode of ``modes``, the results of ``with_options(mode=mode).localize_list(entries,
        image_root, batch_size, return_details=mode in details)``, with one forward pass per
        query for all modes and one matching + PnP for the modes that re-rank alike (full and
        R+P): the same poses and statuses for less work (each result's ``timings`` are the
        seconds of its stages, a shared stage counted in each mode)."""
        localizers = {mode: self.with_options(mode=mode) for mode in modes}

        def localize(query: PreparedQuery, maps: QueryMaps, seconds: float) -> dict:
            shared: dict = {}  # the re-ranking of the modes that re-rank alike
            return {
                mode: loc._localize_safely(query, maps, seconds, mode in details, shared)
                for mode, loc in localizers.items()
            }

        results: dict[str, list[QueryResult]] = {mode: [] for mode in modes}
        for item in self._iter_queries(
            entries, image_root, batch_size, progress, None, None, localize
        ):
            for mode in modes:
                results[mode].append(item if isinstance(item, QueryResult) else item[mode])
        return results

    def _iter_queries(
        self,
        entries: Sequence[QueryEntry],
        image_root: str | Path,
        batch_size: int,
        progress: bool,
        candidates: Mapping[str, Sequence[str]] | None,
        priors: Mapping[str, Pose] | None,
        run: Callable[[PreparedQuery, QueryMaps, float], Any],
    ) -> Iterator[Any]:
        """Per entry, in list order: its failure result when it cannot be prepared, else
        ``run(query, maps, network_seconds)`` (queries of one batch and size share a forward
        pass)."""
        from tqdm import tqdm

        self._require_map()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        image_root = Path(image_root)
        with tqdm(total=len(entries), disable=not progress, desc="localize", unit="query") as bar:
            for start in range(0, len(entries), batch_size):
                batch = [
                    self._prepare(e, image_root, candidates, priors)
                    for e in entries[start : start + batch_size]
                ]
                prepared = [item for item in batch if isinstance(item, PreparedQuery)]
                done = [None] * len(prepared)
                for i, maps, seconds in self._network_passes(prepared):
                    done[i] = run(prepared[i], maps, seconds)
                outcomes = iter(done)
                for item in batch:
                    bar.update()
                    yield next(outcomes) if isinstance(item, PreparedQuery) else item

    def localize(
        self,
        image: np.ndarray,
        camera: Camera,
        name: str = "query",
        candidates: Sequence[str] | None = None,
        prior: Pose | None = None,
        return_details: bool = False,
    ) -> QueryResult:
        """Localize one ``(H, W, 3)`` RGB float image with its (native-resolution) camera.

        Args:
            candidates: keyframe names to re-rank (best first) instead of our retrieval.
            prior: a world-to-query pose (tracking: the previous frame's pose). Its nearest
                keyframes looking the same way (``prior_candidates``) replace the retrieval; their
                matches and PnP give the start as usual, and the prior itself is the start only
                when no candidate passes PnP (then ``refined`` when the refinement passes its
                checks, else ``prior_only`` with the prior pose).
        """
        self._require_map()
        tic = time.perf_counter()
        hints = self._hints(candidates, prior)
        tensor, camera = self._prepare_image(image, camera)
        query = PreparedQuery(name, tensor, camera, time.perf_counter() - tic, *hints)
        return self._localize_prepared([query], return_details)[0]

    @torch.no_grad()
    def _network(self, images: torch.Tensor) -> list[QueryMaps]:
        """One forward pass for a batch of same-size ``(B, 3, H, W)`` images."""
        out = run_network(
            self.model.extractor,
            images,
            self.options.hypercolumn,
            descriptor_scales(self.database.options),
            self.options.torch_dtype,
            self.device,
            descriptor=self.database.options.descriptor,
        )
        synchronize(self.device)  # queued kernels belong to the network's seconds
        return [
            QueryMaps(
                out.global_descriptor[b],
                out.hypercolumn[b],
                tuple(f[b] for f in out.features),
                tuple(c[b] for c in out.confidences),
            )
            for b in range(len(images))
        ]

    def _network_passes(
        self, prepared: list[PreparedQuery]
    ) -> Iterator[tuple[int, QueryMaps, float]]:
        """Per prepared query: its index, its network outputs and the network's seconds per
        query; queries of the same size share a forward pass."""
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, query in enumerate(prepared):
            groups.setdefault(tuple(query.image.shape), []).append(i)
        for indices in groups.values():
            tic = time.perf_counter()
            maps = self._network(torch.stack([prepared[i].image for i in indices]))
            seconds = (time.perf_counter() - tic) / len(indices)
            yield from ((i, query_maps, seconds) for i, query_maps in zip(indices, maps))

    @torch.no_grad()
    def _localize_prepared(
        self, prepared: list[PreparedQuery], return_details: bool
    ) -> list[QueryResult]:
        """The results of prepared queries, in the order given."""
        self._require_map()
        results: list[QueryResult | None] = [None] * len(prepared)
        for i, maps, seconds in self._network_passes(prepared):
            results[i] = self._localize_safely(prepared[i], maps, seconds, return_details)
        return results

    @torch.no_grad()
    def _localize_safely(
        self,
        query: PreparedQuery,
        maps: QueryMaps,
        seconds: float,
        return_details: bool,
        shared: dict | None = None,
    ) -> QueryResult:
        """:meth:`_localize_one`, a failure result when a stage raises (per-query failure is
        data)."""
        try:
            return self._localize_one(query, maps, seconds, return_details, shared)
        except (RuntimeError, ValueError) as err:
            logger.exception("query %s failed", query.name)
            return QueryResult.failure(query.name, f"{type(err).__name__}: {err}")

    def _candidates(
        self, query: PreparedQuery, maps: QueryMaps
    ) -> tuple[Retrieval, list[int], Start]:
        """The retrieval, the candidates (the keyframes near the prior, else the retrieved or
        given ones) and the fallback start: the prior (with why it found no candidates, if so),
        else the top-1 keyframe's pose."""
        if query.prior is not None:
            found = self.geometry.prior_candidates(
                self.database, query.prior, query.camera, self.options.prior_candidates
            )
            start = Start(query.prior, QueryStatus.PRIOR_ONLY, found.problem)
            return NO_RETRIEVAL, list(found.keyframes), start
        retrieval = self.retrieval_index.retrieve(
            maps.global_descriptor, maps.hypercolumn, query.candidates
        )
        candidates = list(retrieval.candidates)
        start = Start(self.database.poses[candidates[0]], QueryStatus.RETRIEVAL_ONLY)
        return retrieval, candidates, start

    def _reranking(
        self,
        query: PreparedQuery,
        maps: QueryMaps,
        candidates: list[int],
        shared: dict | None,
    ) -> Reranking | None:
        """The candidates' matches and PnP (none in mode R+A or without candidates); ``shared``
        keeps them for the localizers of other modes (see :meth:`_localize_one`)."""
        if not self.plan.reranks or not candidates:
            return None
        key = (tuple(candidates), self.plan.light)
        rerank = None if shared is None else shared.get(key)
        if rerank is None:
            matches, seconds = self._matches(candidates, maps, query.camera)
            rerank = rerank_candidates(candidates, matches, query.camera, self.options, seconds)
        if shared is not None:
            shared[key] = rerank
        return rerank

    def _matches(
        self, keyframes: list[int], maps: QueryMaps, camera: Camera
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], float]:
        """The keyframes' matches into the query (the light subset of their points in light
        mode) and the seconds they took."""
        tic = time.perf_counter()
        subset = self.light_subset if self.plan.light else None
        matches = candidate_matches(
            self.database, keyframes, maps.hypercolumn, camera, self.options, subset
        )
        return matches, time.perf_counter() - tic

    def _start(
        self, query: PreparedQuery, candidates: list[int], rerank: Reranking | None, fallback: Start
    ) -> tuple[Start, list[int], Evidence, Candidate | None]:
        """The start of the refinement, its observers (the keyframes whose features the LM
        uses), the evidence it is checked against and the winning candidate: the best PnP pose
        with its inliers, else the fallback start with every re-ranked candidate's matches."""
        opts = self.options
        ranked = rerank.ranked() if rerank else []
        if ranked:
            winner = ranked[0]
            observers = [c.keyframe for c in ranked[: opts.refine_candidates]]
            mask = torch.from_numpy(winner.pnp.inlier_mask)
            inliers = (winner.p2d[mask], winner.p3d[mask])
            start = Start(winner.pnp.q_from_world, QueryStatus.PNP_ONLY)
            return start, observers, Evidence(inliers=inliers, start=start.pose), winner
        if query.prior is not None:
            observers = candidates[: opts.refine_candidates]
        elif not self.plan.reranks:
            observers = candidates[:1]
        else:
            observers = candidates[: opts.fallback_candidates]  # None: all (the reference)
        if rerank is None:
            return fallback, observers, Evidence(), None
        message = fallback.message or "no candidate passed PnP"
        support = [(c.p2d, c.p3d) for c in rerank.candidates]
        return replace(fallback, message=message), observers, Evidence(support=support), None

    def _localize_one(
        self,
        query: PreparedQuery,
        maps: QueryMaps,
        network_seconds: float,
        return_details: bool,
        shared: dict | None = None,
    ) -> QueryResult:
        """The candidates (retrieved, given, or the keyframes near a prior), their matches and
        PnP, then the LM from the best PnP pose, or from the fallback start (the prior, else the
        top-1 keyframe's pose) without one. ``shared`` keeps the re-ranking of this query for
        the localizers of other modes (the same candidates and point subset re-rank alike)."""
        retrieval, candidates, fallback = self._candidates(query, maps)
        rerank = self._reranking(query, maps, candidates, shared)
        start, observers, evidence, winner = self._start(query, candidates, rerank, fallback)
        tic, refinement = time.perf_counter(), None
        if self.plan.refines and observers:
            refinement = self._refine(observers, maps, query.camera, start.pose)
        seconds = StageSeconds(network_seconds, time.perf_counter() - tic)
        if rerank is None and refinement is not None and refinement.pose is not None:
            # R+A: matches to check the refined pose against
            support, matching = self._matches(observers, maps, query.camera)
            evidence = replace(evidence, support=support)
            seconds = replace(seconds, matching=matching)
        keyframe = winner.keyframe if winner else (candidates[0] if candidates else None)
        outcome = Outcome(
            query, maps, retrieval, start.pose, start.status, start.message, refinement,
            evidence, rerank, winner, keyframe, seconds, return_details,
        )  # fmt: skip
        return verdict(outcome, self.options, self.database, self.geometry)

    def _refine(
        self, observers: list[int], maps: QueryMaps, camera: Camera, T_init: Pose
    ) -> Refinement:
        """Coarse-to-fine LM from ``T_init`` against the observers' cached features."""
        return refine_pose(
            self.optimizers,
            [self.database.keyframe(i) for i in observers],
            maps.features,
            maps.confidences,
            camera,
            T_init,
            self.options.levels,
            self.light_subset if self.plan.light else None,
        )

    def light_subset(self, n: int) -> np.ndarray:
        """Indices of the points kept in light mode (fixed seed 0, as the reference)."""
        if n <= self.options.light_points:
            return np.arange(n)
        return np.sort(np.random.RandomState(0).choice(n, self.options.light_points, replace=False))

    def with_options(self, **changes) -> Localizer:
        """A localizer sharing this model and map with some options changed (e.g. the mode)."""
        options = replace(self.options, **changes)
        other = Localizer(
            self.model, options, self.device, self.localization, self.default_database_options
        )
        if options.hypercolumn != self.options.hypercolumn:
            raise ValueError(
                f"mode {options.mode!r} needs another database ({options.hypercolumn} "
                "hypercolumns): build a new Localizer and call load_map"
            )
        if other.pad != self.pad:
            raise ValueError(
                f"pad {other.pad} needs another database (this one samples with pad {self.pad}): "
                "build a new Localizer and call load_map"
            )
        if self.database is not None:
            other._attach(self.database, self.images_root)
        return other
