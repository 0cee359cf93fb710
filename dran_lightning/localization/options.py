"""Options of the localization pipeline (the signature is the config)."""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Literal, TypedDict, get_args, get_type_hints

import torch

from ..io.checkpoint import read_localizer_options
from .database import DatabaseOptions
from .features import MATCH_PIXELS, MatchPixel
from .matching import SCREENS, Screen
from .pnp import PNP_BACKENDS, PnPBackend

Mode = Literal["full", "R+A", "R+P", "light"]
MODES: tuple[str, ...] = get_args(Mode)
ComputeDtype = Literal["float32", "bfloat16"]
MatchOrder = Literal["keyframe", "reference"]
Whitening = Literal["auto", "none", "pca", "file"]
#: Keyframes from which ``LocalizerOptions.whitening`` "auto" learns a PCA whitening on the map.
AUTO_PCA_KEYFRAMES = 500


#: The number fields of :class:`LocalizerOptions`: type, lower bound, upper bound, and whether
#: the lower bound is excluded (``pad`` and ``lm_damping`` may also be None).
_RANGES: dict[str, tuple[type, float, float, bool]] = {
    "retrieval_top_k": (int, 1, math.inf, False),
    "num_candidates": (int, 1, math.inf, False),
    "retrieval_shortlist": (int, 0, math.inf, False),
    "ratio_factor": (float, 0, 1, True),
    "ratio": (float, 0, 1, True),
    "pnp_max_error": (float, 0, math.inf, True),
    "pnp_min_matches": (int, 0, math.inf, False),
    "pnp_min_inliers": (int, 0, math.inf, False),
    "pnp_min_inlier_ratio": (float, 0, 1, False),
    "refine_candidates": (int, 1, math.inf, False),
    "fallback_candidates": (int, 1, math.inf, False),
    "prior_candidates": (int, 1, math.inf, False),
    "lm_iters": (int, 1, math.inf, False),
    "lm_damping": (float, 0, math.inf, False),
    "pad": (int, 0, math.inf, False),
    "light_points": (int, 1, math.inf, False),
    "whitening_shrinkage": (float, 0, math.inf, False),
    "match_chunk_bytes": (int, 1, math.inf, False),
}


@dataclass(frozen=True)
class LocalizerOptions:
    """Knobs of the pipeline.

    The defaults are ours; :data:`PRESETS` holds the reference's settings per benchmark
    (``reference-cmu``, ``reference-aachen``, ``reference-robotcar``). Where ours differ from the
    reference's (N = 5, ratio 0.9 at k = 0.12 h w on raw cosines, OpenCV PnP gated at more than
    12 matches and 5 inliers with 12 px, 4a + 2 match pixels in the reference's order, the
    benchmark's pad and LM iterations), each field below says so.

    Attributes:
        mode: "full" (R+P+A), "R+A", "R+P" or "light".
        retrieval_top_k: keyframes retrieved (reported); the first ``num_candidates`` are matched.
        retrieval_filter: a regular expression (``re.search``) that a keyframe name must match to
            be retrieved, e.g. ``/rear/`` for one camera of a multi-camera map; None = all.
        num_candidates: keyframes re-ranked by matching + PnP (the reference's ``num_dbs`` = 5).
        retrieval_shortlist: keyframes (most similar by global descriptor) re-ranked by the sum
            of their descriptor rank and their rank by a cheap local score before the first
            ``num_candidates`` are matched (``retrieval``; not in the reference, 0); at most
            ``num_candidates`` = the descriptor order alone. Ours: 50 (about 55 ms a query on 2
            EPYC cores, ``benchmarks/bench_scale.py``).
        ratio_factor: the ratio test's rank, a share of the query map's cells: ``k = int(factor
            * h * w)``. Ours: 0.003 on centred hypercolumns (it accepts about half the points;
            the reference's 0.12, 0.006 for RobotCar, accepts all of them once centred).
        ratio: the ratio test's threshold: a match is kept when ``ratio**2 * best >= k-th
            best`` (the reference's 0.9).
        center_hypercolumns: subtract the query map's mean hypercolumn before the correlation
            (``matching``; not in the reference, which is ``False``): without it the ratio test
            rejects nearly every point for networks whose hypercolumns are not sparse.
        unique_cells: per candidate, keep only the best match of each query cell (not in the
            reference; see ``matching.best_per_cell``).
        match_pixel: the pixel of a matched stride-4 cell: "center" (4a + 1.5, ours) or
            "reference" (4a + 2, ``features.match_pixels``).
        match_order: the order of a candidate's matches at PnP, which picks RANSAC's samples:
            "keyframe" (the order of the keyframe's points in the map database, ours) or
            "reference" (the points of the candidates by first appearance, candidates in
            retrieval order; ``rerank.reference_order``).
        pnp_backend: "pycolmap" (LO-RANSAC + refinement, ours) or "opencv" (the reference's P3P
            RANSAC + iterative ``solvePnP``; ``pnp.PNP_BACKENDS``).
        pnp_max_error: RANSAC threshold in pixels (at a longer image side of 1024 when
            ``pnp_scale_error``).
        pnp_scale_error: scale ``pnp_max_error`` from 1024 px to the query's longer side (ours;
            the reference takes 12 px at the resolution of the network input).
        pnp_min_matches: fewer matches than this and PnP is not run (``pnp``; the reference's
            13, i.e. more than 12).
        pnp_min_inliers: a PnP with fewer inliers than this fails (``pnp``; the reference's 5).
        pnp_min_inlier_ratio: a PnP whose inliers are a smaller share of its matches fails (not
            in the reference): on junk queries (noise, mirrored images) RANSAC still finds tens
            of consistent matches, but among thousands. The value goes with the ratio test:
            the fewer matches it accepts, the larger the inlier shares of good and junk images
            alike (``benchmarks/bench_presets.py --gate`` measures them).
        refine_candidates: candidates (best inlier counts first) whose features the LM uses.
        fallback_candidates: without a PnP success, the candidates (retrieval order) whose
            features the LM uses from the first one's pose; None = every candidate (the
            reference). Ours: 1, the keyframe whose pose the LM starts from: with every
            candidate's points the refinement costs ``num_candidates`` times as much, for the
            same recall on ``benchmarks/bench_scale.py``'s city (docs/results.md §5).
        prior_candidates: with a prior pose, the keyframes near it (nearest first) that are
            matched and re-ranked in place of the retrieval's.
        lm_iters: LM iterations per level (reference: 100 CMU, 150 Aachen).
        lm_damping: None = the checkpoint's learned per-level damping (the reference); a number
            = that fixed damping for every level and DoF (for a model whose damping, learned
            with few training iterations, stalls the many iterations of localization). A
            checkpoint may record its own value (:func:`checkpoint_options`): the embedded
            weights record 0 with lm_iters 50.
        pad: border in pixels inside which the LM and the map database's samples are invalid;
            None = the pad of the checkpoint's localization settings when it records them
            (``io.checkpoint.read_localization_settings``: Aachen 1, CMU 2), else its training
            pad.
        light_points: points per candidate in light mode (sampled with a fixed seed).
        whitening: of the retrieval descriptors: "auto" (ours: "pca" for a map of at least
            :data:`AUTO_PCA_KEYFRAMES` keyframes, else "none"), "none", "pca" (learned on the
            map database's descriptors, the reference's ``pcawhitenlearn`` for CMU and RobotCar,
            all dimensions when there are more keyframes than dimensions) or "file" (a cirtorch
            ``Lw`` file, ``whitening_file``: the reference's ``sfm120k_whiten_ms.pth`` for
            Aachen). Learned on a few keyframes the whitening lost night queries on ``make
            demo``'s 40-keyframe street; on a procedural city of 1,000 and 5,000 it keeps the
            queries' places among the retrieved keyframes (``docs/results.md``).
        whitening_file: the ``Lw`` file of ``whitening`` "file" (read only then).
        whitening_shrinkage: of ``whitening`` "pca": added to every eigenvalue, relative to their
            mean (``models.fit_pca_lw``; ours 0.3, the reference's 0).
        compute_dtype: "float32" or "bfloat16" (network under autocast + channels-last, and the
            correlation; LM and PnP stay float32/float64). bfloat16 runs only where the hardware
            computes it natively; elsewhere the localizer warns and runs float32
            (``dran_lightning.hardware``, override ``DRAN_BF16=0|1``).
        match_screen: how the float32 correlation is screened (the matches are the plain
            float32 product's either way, ``matching``): "auto" (the fastest on this hardware,
            ``matching.resolve_screen``), "subspace" (a product in the rows' leading principal
            directions, bounded by the residuals; "subspace_bf16": that product in bf16, or
            the full bf16 product where the rows have no small subspace),
            "bfloat16" (the full bf16 product with its rounding bound) or "none" (the plain
            product). The bf16 screens are fast only where bf16 is native.
        match_chunk_bytes: bound on the similarity block held at once.
    """

    mode: Mode = "full"
    retrieval_top_k: int = 5
    retrieval_filter: str | None = None
    num_candidates: int = 5
    retrieval_shortlist: int = 50
    ratio_factor: float = 0.003
    ratio: float = 0.9
    center_hypercolumns: bool = True
    unique_cells: bool = True
    match_pixel: MatchPixel = "center"
    match_order: MatchOrder = "keyframe"
    pnp_backend: PnPBackend = "pycolmap"
    pnp_max_error: float = 12.0
    pnp_scale_error: bool = True
    pnp_min_matches: int = 12
    pnp_min_inliers: int = 12
    pnp_min_inlier_ratio: float = 0.15
    refine_candidates: int = 1
    fallback_candidates: int | None = 1
    prior_candidates: int = 2
    lm_iters: int = 100
    lm_damping: float | None = None
    pad: int | None = None
    light_points: int = 512
    whitening: Whitening = "auto"
    whitening_file: str | None = None
    whitening_shrinkage: float = 0.3
    compute_dtype: ComputeDtype = "float32"
    match_screen: Literal["auto", Screen] = "auto"
    match_chunk_bytes: int = 128 * 2**20

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name, choices in (
            ("compute_dtype", get_args(ComputeDtype)),
            ("match_pixel", MATCH_PIXELS),
            ("match_order", get_args(MatchOrder)),
            ("pnp_backend", tuple(PNP_BACKENDS)),
            ("whitening", get_args(Whitening)),
            ("match_screen", ("auto", *SCREENS)),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        if self.whitening == "file" and not self.whitening_file:
            raise ValueError(
                "whitening 'file' needs whitening_file (--whitening-file PATH): a cirtorch Lw "
                "file such as sfm120k_whiten_ms.pth, the learned whitening of the reference's "
                "Aachen set-up (preset reference-aachen), which cannot be shipped here"
            )
        if self.whitening_file and self.whitening != "file":
            raise ValueError(
                f"whitening_file {self.whitening_file!r} is read only with whitening 'file', "
                f"not {self.whitening!r}"
            )
        self._check_numbers()
        if self.retrieval_filter is not None:
            try:
                re.compile(self.retrieval_filter)
            except re.error as err:
                raise ValueError(f"retrieval_filter {self.retrieval_filter!r}: {err}") from None

    def _check_numbers(self) -> None:
        """Every number field is a number of its type, finite, in its range (:data:`_RANGES`)."""
        for name, (kind, low, high, low_open) in _RANGES.items():
            value = getattr(self, name)
            if value is None and name in ("pad", "lm_damping", "fallback_candidates"):
                continue
            is_kind = isinstance(value, numbers.Integral if kind is int else numbers.Real)
            if isinstance(value, bool) or not is_kind or not math.isfinite(value):
                expected = "an integer" if kind is int else "a finite number"
                raise ValueError(f"{name} must be {expected}, got {value!r}")
            if value < low or (low_open and value == low) or value > high:
                bounds = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
                if high == math.inf:
                    bounds = f"{'>' if low_open else '>='} {low:g}"
                raise ValueError(f"{name} must be {bounds}, got {value!r}")

    @property
    def hypercolumn(self) -> str:
        return "light" if self.mode == "light" else "full"

    @property
    def levels(self) -> tuple[int, ...]:
        return (1, 0) if self.mode == "light" else (2, 1, 0)

    @property
    def torch_dtype(self) -> torch.dtype | None:
        return torch.bfloat16 if self.compute_dtype == "bfloat16" else None


#: The reference's choices common to its benchmarks (docs/reference.md §4.1, 4.2, 8.1-8.3): fields
#: of :class:`LocalizerOptions` and of the database's ``DatabaseOptions``.
_REFERENCE: dict[str, Any] = {
    "num_candidates": 5,
    "retrieval_shortlist": 0,
    "whitening_shrinkage": 0.0,
    "ratio": 0.9,
    "ratio_factor": 0.12,
    "center_hypercolumns": False,
    "unique_cells": False,
    "match_pixel": "reference",
    "match_order": "reference",
    "pnp_backend": "opencv",
    "pnp_max_error": 12.0,
    "pnp_scale_error": False,
    "pnp_min_matches": 13,
    "pnp_min_inliers": 5,
    "pnp_min_inlier_ratio": 0.0,
    "refine_candidates": 1,
    "fallback_candidates": None,
    "lm_damping": None,
    # DatabaseOptions
    "resize": "reference",
    "resize_max": 1024,
    "point_set": "reference",
    "descriptor": "global",
    "multiscale": True,
    "min_track_length": 3,
    "storage": "exact",  # the float32 samples the reference computes
}
_REFERENCE_CMU = {
    **_REFERENCE,
    "retrieval_top_k": 10,
    "pad": 2,
    "lm_iters": 100,
    "whitening": "pca",
}

#: Named sets of option values (fields of :class:`LocalizerOptions` and of the database's
#: ``DatabaseOptions``), for ``--preset``, ``preset:`` in config files, :func:`preset_options`
#: and ``Localizer.from_checkpoint(preset=...)``. ``ours`` is the defaults; ``reference-*`` are
#: the reference's settings per benchmark (docs/reference.md §8.2): CMU (pad 2, 100 LM iterations,
#: PCA whitening learned on the database, top 10 retrieved), Aachen (pad 1, 150 iterations, the
#: learned ``sfm120k_whiten_ms.pth`` whitening, which the user gives as ``whitening_file``: the
#: options refuse the preset without it, top 50) and RobotCar (as CMU with the ratio-test
#: factor 0.006, top 20); ``reference`` is the CMU variant.
PRESETS: dict[str, dict[str, Any]] = {
    "ours": {},
    "reference": _REFERENCE_CMU,
    "reference-cmu": _REFERENCE_CMU,
    "reference-aachen": {
        **_REFERENCE,
        "retrieval_top_k": 50,
        "pad": 1,
        "lm_iters": 150,
        "whitening": "file",
    },
    "reference-robotcar": {**_REFERENCE_CMU, "retrieval_top_k": 20, "ratio_factor": 0.006},
}


def _preset(name: str) -> dict[str, Any]:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {tuple(PRESETS)}")
    return PRESETS[name]


def preset_options(name: str, base: dict[str, Any] | None = None, **changes) -> LocalizerOptions:
    """The :class:`LocalizerOptions` of preset ``name`` (its localizer fields) over ``base``
    (e.g. a checkpoint's :func:`checkpoint_options`), with ``changes`` (e.g. ``whitening_file=``
    for ``reference-aachen``)."""
    fields = LocalizerOptions.__dataclass_fields__
    values = {k: v for k, v in _preset(name).items() if k in fields}
    return LocalizerOptions(**{**(base or {}), **values, **changes})


def checked_options(values: dict[str, Any], where: str) -> dict[str, Any]:
    """``values`` if they are valid :class:`LocalizerOptions` fields, else a ValueError that
    starts with ``where`` and names the unknown fields or the invalid value."""
    unknown = sorted(set(values) - set(LocalizerOptions.__dataclass_fields__))
    if unknown:
        raise ValueError(f"{where}: unknown localizer options {unknown}")
    try:
        LocalizerOptions(**values)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: invalid localizer options {values}: {error}") from None
    return values


def checkpoint_options(path=None) -> dict[str, Any]:
    """The :class:`LocalizerOptions` values a checkpoint records (``io.checkpoint``'s
    ``read_localizer_options``; ``path`` None: the embedded weights), checked; ``{}`` when none.

    They replace the defaults only: a preset's and the user's values replace them.
    """
    return checked_options(read_localizer_options(path), f"checkpoint {path or 'embedded'}")


def preset_database_options(name: str) -> dict[str, Any]:
    """The map database fields (``DatabaseOptions``) of preset ``name``, for ``load_map``."""
    fields = LocalizerOptions.__dataclass_fields__
    return {k: v for k, v in _preset(name).items() if k not in fields}


@dataclass(frozen=True)
class ResolvedOptions:
    """The options of a run, from :func:`resolve_options`.

    Attributes:
        localizer: the :class:`LocalizerOptions` that run.
        database: the map database fields (``DatabaseOptions`` but its ``DERIVED``) that the
            preset or the given values set, for ``Localizer.load_map``.
        recorded: the checkpoint's recorded localizer options that run (those that neither the
            preset nor a given value replaced), for the run summary.
    """

    localizer: LocalizerOptions
    database: dict[str, Any] = field(default_factory=dict)
    recorded: dict[str, Any] = field(default_factory=dict)


def option_names() -> tuple[set[str], set[str]]:
    """The names of the :class:`LocalizerOptions` fields and of the user's ``DatabaseOptions``
    fields (all but its ``DERIVED``)."""
    database = {f.name for f in fields(DatabaseOptions)} - set(DatabaseOptions.DERIVED)
    return set(LocalizerOptions.__dataclass_fields__), database


def resolve_options(
    checkpoint=None,
    preset: str | None = None,
    *given: Mapping[str, Any],
    recorded: bool = True,
) -> ResolvedOptions:
    """The options of a run: every entry point (``dran localize|benchmark|demo``,
    ``Localizer.from_checkpoint``, the predict module) resolves them here.

    Precedence, lowest first: the dataclass defaults, the localizer options the ``checkpoint``
    records (:func:`checkpoint_options`; ``checkpoint`` None = the embedded weights; skipped
    with ``recorded`` False), the ``preset`` (:data:`PRESETS`; None = ``ours``), then each
    mapping of ``given`` in turn (e.g. a config file's values, then the command line's). Only
    the fields a mapping holds count as given: an explicit value equal to its default replaces
    the checkpoint's and the preset's all the same.

    Raises:
        TypeError: a given name that is no option (naming it).
        ValueError: an unknown preset, or values that are no valid options (naming the field).
    """
    localizer_names, database_names = option_names()
    merged: dict[str, Any] = {}
    for values in given:
        unknown = sorted(set(values) - localizer_names - database_names)
        if unknown:
            raise TypeError(f"unknown options {unknown}")
        merged.update(values)
    stated = {**_preset(preset or "ours"), **merged}
    kept = checkpoint_options(checkpoint) if recorded else {}
    kept = {k: v for k, v in kept.items() if k not in stated}
    values = {**kept, **{k: v for k, v in stated.items() if k in localizer_names}}
    database = {k: v for k, v in stated.items() if k in database_names}
    return ResolvedOptions(LocalizerOptions(**values), database, kept)


def _given_type(cls: type, name: str) -> type:
    """A ``TypedDict`` of the fields of the dataclass ``cls``, every key optional."""
    hints = get_type_hints(cls)
    return TypedDict(name, {f.name: hints[f.name] for f in fields(cls)}, total=False)


#: Some :class:`LocalizerOptions` fields, as a config's ``options: {mode: full, lm_iters: 100}``
#: gives them: a mapping holds only what was given (:func:`resolve_options`), its keys and
#: values typed as the fields.
GivenLocalizerOptions = _given_type(LocalizerOptions, "GivenLocalizerOptions")
#: Some ``DatabaseOptions`` fields, as :data:`GivenLocalizerOptions` (``database_options:
#: {resize_max: 1024}``).
GivenDatabaseOptions = _given_type(DatabaseOptions, "GivenDatabaseOptions")
