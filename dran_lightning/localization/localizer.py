"""The localization pipeline: retrieval, sparse-to-dense re-ranking + PnP, feature-metric LM.

Per query (spec 4 and 8.3, with the database cache of ``database``):

1. one forward pass of the network (global descriptor, hypercolumn, 3 feature levels);
2. retrieval of the top-K keyframes by descriptor dot product (optional PCA whitening fitted on
   the database descriptors);
3. the points of the top-N candidates matched against the query hypercolumn in one batched
   product with the ratio test (``matching``);
4. PnP + RANSAC per candidate (``pnp``, the threshold scaled from 12 px at 1024 px to the query
   resolution); the candidate with most inliers wins (first on ties, candidates in retrieval order);
5. coarse-to-fine feature-metric LM from the PnP pose against the winner's cached features (or
   the ``refine_candidates`` best candidates'); without a PnP success, from the top-1 keyframe's
   pose against all candidates' observations (the reference's fallback).

Modes (the paper's Table II): ``full`` (R+P+A), ``R+A`` (refine the top-1 keyframe's pose with
its features, no PnP), ``R+P`` (PnP only) and ``light`` (light hypercolumns, 512 points per
candidate, the two finest levels; needs a database built with ``hypercolumn="light"``).
Every query returns a :class:`QueryResult` with a pose and a status; nothing raises mid-list.
"""

from __future__ import annotations

import copy
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dran_lightning import hardware
from dran_lightning.geometry import Camera
from dran_lightning.io.checkpoint import load_dran
from dran_lightning.io.images import read_image
from dran_lightning.io.lists import QueryEntry
from dran_lightning.optim import FixedDamping

from .database import DatabaseOptions, MapDatabase
from .features import prepare_image
from .matching import best_per_cell, match_sparse_to_dense
from .options import LocalizerOptions
from .pnp import PnPResult, estimate_pose_pnp
from .refine import refine_pose
from .results import QueryDetails, QueryResult

logger = logging.getLogger(__name__)


def synchronize(device: torch.device) -> None:
    """Wait for the work queued on a CUDA ``device``, so that a stage's seconds are its own."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


PNP_REFERENCE_SIZE = 1024


class Localizer:
    """Localize query images in a map with a DRAN model.

    Args:
        model: a :class:`~dran_lightning.models.DRAN` (network + per-level LM optimizers).
        options: :class:`LocalizerOptions`.
        device: where everything runs.

    Example::

        loc = Localizer.from_checkpoint(None, device="cpu", mode="full")
        loc.load_map("sfm/", "images/")
        results = loc.localize_list(read_query_list("queries.txt"), "images/")
    """

    def __init__(self, model, options: LocalizerOptions | None = None, device="cpu"):
        self.device = torch.device(device)
        options = options or LocalizerOptions()  # bfloat16 only where it is native
        dtype = hardware.compute_dtype(options.compute_dtype, self.device)
        self.options = replace(options, compute_dtype=dtype)
        self.model = model.eval().to(self.device)
        # Own copies of the (tiny) per-level optimizers, so that options never leak between
        # localizers sharing a model.
        self.optimizers = copy.deepcopy(self.model.optimizer)
        for optimizer in self.optimizers:
            optimizer.num_iters = self.options.lm_iters
            if self.options.lm_damping is not None:
                optimizer.dampingnet = FixedDamping(self.options.lm_damping)
        self.database: MapDatabase | None = None
        self.images_root: Path | None = None
        self._whitening: tuple[torch.Tensor, torch.Tensor] | None = None
        self._db_descriptors: torch.Tensor | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device="cpu", **options) -> Localizer:
        """Load a checkpoint of ours (``dran import-weights`` / training); None = embedded default.

        ``options`` are :class:`LocalizerOptions` fields.
        """
        return cls(load_dran(path), LocalizerOptions(**options), device)

    def database_options(self, **overrides) -> DatabaseOptions:
        """The :class:`DatabaseOptions` matching this localizer (hypercolumn kind, LM pad)."""
        values = {"hypercolumn": self.options.hypercolumn, "pad": self.model.pad, **overrides}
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
            database: cache file; default ``<sfm>/dran-<hypercolumn>.h5``.
            rebuild: rebuild a cache made with other weights instead of failing.
            database_options: :class:`DatabaseOptions` overrides (e.g. ``resize_max``, ``half``).
        """
        options = self.database_options(**database_options)
        path = Path(database) if database else Path(sfm) / f"dran-{options.hypercolumn}.h5"
        self.database = MapDatabase.build(
            path,
            sfm,
            images,
            self.model.extractor,
            options,
            rebuild=rebuild,
            device=self.device,
            compute_dtype=self.options.torch_dtype,
            progress=progress,
        )
        if self.database.options.hypercolumn != self.options.hypercolumn:
            raise ValueError(
                f"mode {self.options.mode!r} needs a {self.options.hypercolumn} hypercolumn "
                f"database, {path} has {self.database.options.hypercolumn}"
            )
        self.images_root = Path(images)
        descriptors = self.database.global_descriptors
        self._whitening = None
        if self.options.whitening and len(descriptors) > 2:
            from dran_lightning.models import fit_pca_whitening

            self._whitening = tuple(t.to(self.device) for t in fit_pca_whitening(descriptors))
        self._db_descriptors = self._whiten(descriptors)
        return self.database

    def _whiten(self, x: torch.Tensor) -> torch.Tensor:
        if self._whitening is None:
            return x
        weight, bias = self._whitening
        return F.normalize(x @ weight.T + bias, dim=-1)

    def localize_list(
        self,
        entries: list[QueryEntry],
        image_root: str | Path,
        batch_size: int = 1,
        progress: bool = False,
        return_details: bool = False,
    ) -> list[QueryResult]:
        """Localize every entry of a query list; unreadable images are reported failed."""
        from tqdm import tqdm

        image_root = Path(image_root)
        results: list[QueryResult] = []
        for start in tqdm(
            range(0, len(entries), batch_size), disable=not progress, desc="localize"
        ):
            batch = entries[start : start + batch_size]
            prepared, failed = [], {}
            for entry in batch:
                t0 = time.perf_counter()
                try:
                    tensor, camera = prepare_image(
                        read_image(image_root / entry.name),
                        entry.camera(),
                        self.database.options.resize_max,
                    )
                    prepared.append((entry.name, tensor, camera, time.perf_counter() - t0))
                except (FileNotFoundError, ValueError) as err:
                    logger.warning("query %s failed: %s", entry.name, err)
                    failed[entry.name] = QueryResult(entry.name, "failed", None, message=str(err))
            done = {r.name: r for r in self._localize_prepared(prepared, return_details)}
            results += [failed.get(e.name) or done[e.name] for e in batch]
        return results

    def localize(
        self, image: np.ndarray, camera: Camera, name: str = "query", return_details: bool = False
    ) -> QueryResult:
        """Localize one ``(H, W, 3)`` RGB float image with its (native-resolution) camera."""
        t0 = time.perf_counter()
        tensor, camera = prepare_image(image, camera, self.database.options.resize_max)
        prepared = [(name, tensor, camera, time.perf_counter() - t0)]
        return self._localize_prepared(prepared, return_details)[0]

    @torch.no_grad()
    def _localize_prepared(self, prepared, return_details: bool) -> list[QueryResult]:
        if self.database is None:
            raise RuntimeError("no map loaded: call Localizer.load_map(sfm, images) first")
        results = []
        groups: dict[tuple[int, int], list] = {}
        for item in prepared:
            groups.setdefault(tuple(item[1].shape[-2:]), []).append(item)
        for items in groups.values():
            t0 = time.perf_counter()
            images = torch.stack([it[1] for it in items]).to(self.device)
            images = images.contiguous(memory_format=torch.channels_last)  # see DRANNet.forward
            out = self.model.extractor(
                images,
                outputs=("global", "hypercolumn", "features"),
                hypercolumn=self.options.hypercolumn,
                compute_dtype=self.options.torch_dtype,
            )
            synchronize(self.device)  # queued kernels belong to the network's seconds
            t_net = (time.perf_counter() - t0) / len(items)
            for b, (name, image, camera, t_image) in enumerate(items):
                maps = (
                    out.global_descriptor[b],
                    out.hypercolumn[b],
                    [f[b] for f in out.features],
                    [c[b] for c in out.confidences],
                )
                timings = {"image": t_image, "network": t_net}
                try:
                    result = self._localize_one(name, image, camera, maps, timings, return_details)
                except (RuntimeError, ValueError) as err:  # per-query failure is data
                    logger.exception("query %s failed", name)
                    result = QueryResult(
                        name, "failed", None, message=f"{type(err).__name__}: {err}"
                    )
                results.append(result)
        order = {it[0]: i for i, it in enumerate(prepared)}
        return sorted(results, key=lambda r: order[r.name])

    def _localize_one(self, name, image, camera, maps, timings, return_details) -> QueryResult:
        opts, db = self.options, self.database
        descriptor, hypercolumn, features, confidences = maps
        tic = time.perf_counter()
        scores = self._db_descriptors @ self._whiten(descriptor[None].float())[0]
        k = min(max(opts.retrieval_top_k, opts.num_candidates), len(db))
        retrieved = torch.topk(scores, k).indices.tolist()
        candidates = retrieved[: min(opts.num_candidates, k)]
        timings["retrieval"] = time.perf_counter() - tic
        names = tuple(db.names[i] for i in retrieved[: opts.retrieval_top_k])
        top1 = candidates[0]

        pnp: dict[int, tuple[PnPResult, torch.Tensor, torch.Tensor]] = {}
        if opts.mode != "R+A":
            pnp = self._rerank(candidates, hypercolumn, camera, timings)
        else:
            timings["matching"] = timings["pnp"] = 0.0
        successes = [c for c in candidates if c in pnp and pnp[c][0].success]
        ranked = sorted(successes, key=lambda c: -pnp[c][0].num_inliers)  # stable: retrieval order
        winner = ranked[0] if ranked else top1
        if ranked:
            T_init, status = pnp[winner][0].q_from_world, "pnp_only"
            observers = ranked[: opts.refine_candidates]
            message = ""
        else:
            T_init, status = db.poses[top1], "retrieval_only"
            observers = [top1] if opts.mode == "R+A" else candidates
            message = "" if opts.mode == "R+A" else "no candidate passed PnP"
        pose = T_init
        tic = time.perf_counter()
        if opts.mode != "R+P":
            refined, lm_message = refine_pose(
                self.optimizers,
                [db.keyframe(i) for i in observers],
                features,
                confidences,
                camera,
                T_init,
                opts.levels,
                self.light_subset if opts.mode == "light" else None,
            )
            if refined is not None:
                pose, status = refined, "refined"
            else:
                message = "; ".join(m for m in (message, lm_message) if m)
        timings["refinement"] = time.perf_counter() - tic
        timings["total"] = sum(timings.values())
        details = None
        if return_details:
            p2d, p3d, inl = (
                (pnp[winner][1].numpy(), pnp[winner][2].numpy(), pnp[winner][0].inlier_mask)
                if winner in pnp
                else (np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool))
            )
            details = QueryDetails(image, camera, features, confidences, winner, p2d, p3d, inl)
        best = pnp.get(winner)
        return QueryResult(
            name=name,
            status=status,
            q_from_world=pose.to("cpu", torch.float64),
            num_inliers=best[0].num_inliers if best and best[0].success else 0,
            num_matches=best[0].num_matches if best else 0,
            keyframe=db.names[winner],
            retrieved=names,
            timings=timings,
            message=message,
            details=details,
        )

    def light_subset(self, n: int) -> np.ndarray:
        """Indices of the points kept in light mode (fixed seed 0, as the reference)."""
        if n <= self.options.light_points:
            return np.arange(n)
        return np.sort(np.random.RandomState(0).choice(n, self.options.light_points, replace=False))

    def _rerank(self, candidates, hypercolumn, camera, timings):
        """Match all candidates' points at once, then PnP per candidate."""
        opts, db = self.options, self.database
        tic = time.perf_counter()
        keyframes = [db.keyframe(i) for i in candidates]
        light = opts.mode == "light"
        subsets = [
            self.light_subset(len(kf.p3d)) if light else np.arange(len(kf.p3d)) for kf in keyframes
        ]
        # the full mode takes every point: no indexed copy of the hypercolumns
        ref = torch.cat(
            [kf.hypercolumn[s] if light else kf.hypercolumn for kf, s in zip(keyframes, subsets)]
        )
        matches = match_sparse_to_dense(
            ref[None],
            hypercolumn,
            factor=opts.ratio_factor,
            ratio=opts.ratio,
            max_chunk_bytes=opts.match_chunk_bytes,
            center=opts.center_hypercolumns,
            compute_dtype=opts.torch_dtype,
            screen="none" if opts.torch_dtype else opts.match_screen,
        )
        p2d_all, valid_all = matches.p2d[0].cpu(), matches.valid[0].cpu()
        cells_all, scores_all = matches.cell[0].cpu(), matches.score[0].cpu()
        timings["matching"] = time.perf_counter() - tic
        tic = time.perf_counter()
        max_error = opts.pnp_max_error * float(camera.size.max()) / PNP_REFERENCE_SIZE
        problems, start = [], 0
        for kf, subset in zip(keyframes, subsets):
            stop = start + len(subset)
            valid = valid_all[start:stop].clone()
            if opts.unique_cells:
                index_valid = valid.nonzero().squeeze(1)
                keep = best_per_cell(cells_all[start:stop][valid], scores_all[start:stop][valid])
                valid[index_valid[~keep]] = False
            problems.append((p2d_all[start:stop][valid], kf.p3d[subset].cpu()[valid]))
            start = stop

        def solve(problem):
            return estimate_pose_pnp(
                *problem,
                camera,
                max_error=max_error,
                min_matches=opts.pnp_min_matches,
                min_inliers=opts.pnp_min_inliers,
            )

        # pycolmap releases the GIL: the candidates' RANSACs run side by side (seeded: the same
        # results as one after the other)
        with ThreadPoolExecutor(max(1, min(len(problems), torch.get_num_threads()))) as pool:
            results = list(pool.map(solve, problems))
        out = {
            index: (result, *problem)
            for index, result, problem in zip(candidates, results, problems)
        }
        timings["pnp"] = time.perf_counter() - tic
        return out

    def with_options(self, **changes) -> Localizer:
        """A localizer sharing this model and map with some options changed (e.g. the mode)."""
        options = replace(self.options, **changes)
        if options.hypercolumn != self.options.hypercolumn:
            raise ValueError(
                f"mode {options.mode!r} needs another database ({options.hypercolumn} "
                "hypercolumns): build a new Localizer and call load_map"
            )
        other = Localizer(self.model, options, self.device)
        other.database, other.images_root = self.database, self.images_root
        other._whitening, other._db_descriptors = self._whitening, self._db_descriptors
        return other
