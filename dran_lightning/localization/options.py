"""Options of the localization pipeline (the signature is the config)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Literal, get_args

import torch

from .matching import SCREENS, Screen

Mode = Literal["full", "R+A", "R+P", "light"]
MODES: tuple[str, ...] = get_args(Mode)
ComputeDtype = Literal["float32", "bfloat16"]


@dataclass(frozen=True)
class LocalizerOptions:
    """Knobs of the pipeline.

    The defaults are the reference's Aachen/CMU settings (N = 5, ratio 0.9 at k = 0.12 h w, 12 px
    RANSAC threshold, 100 LM iterations) except choices of ours, each documented below:
    ``center_hypercolumns``, ``unique_cells``, the PnP gates (``pnp_min_inliers`` 12 where the
    reference has 5, ``pnp_min_inlier_ratio``) and the PnP threshold's scaling with the image
    size.

    Attributes:
        mode: "full" (R+P+A), "R+A", "R+P" or "light".
        retrieval_top_k: keyframes retrieved (reported); the first ``num_candidates`` are matched.
        retrieval_filter: a regular expression (``re.search``) that a keyframe name must match to
            be retrieved, e.g. ``/rear/`` for one camera of a multi-camera map; None = all.
        num_candidates: keyframes re-ranked by matching + PnP (the reference's ``num_dbs`` = 5).
        ratio_factor, ratio: the ratio test (``k = int(factor * h * w)``, accept ``ratio**2 *
            best >= k-th best``).
        center_hypercolumns: subtract the query map's mean hypercolumn before the correlation
            (``matching``; not in the reference, which is ``False``): without it the ratio test
            rejects nearly every point for networks whose hypercolumns are not sparse.
        unique_cells: per candidate, keep only the best match of each query cell (not in the
            reference; see ``matching.best_per_cell``).
        pnp_max_error: RANSAC threshold in pixels at a longer image side of 1024 (scaled).
        pnp_min_matches, pnp_min_inliers: PnP gates (see ``pnp``).
        pnp_min_inlier_ratio: a PnP whose inliers are a smaller share of its matches fails (not
            in the reference): on junk queries (noise, mirrored images) RANSAC still finds tens
            of consistent matches, but among thousands.
        refine_candidates: candidates (best inlier counts first) whose features the LM uses.
        prior_candidates: with a prior pose, the keyframes near it (nearest first) that are
            matched and re-ranked in place of the retrieval's.
        lm_iters: LM iterations per level (reference: 100 CMU, 150 Aachen).
        lm_damping: None = the checkpoint's learned per-level damping (the reference); a number
            = that fixed damping for every level and DoF (for a model whose damping, learned
            with few training iterations, stalls the many iterations of localization).
        light_points: points per candidate in light mode (sampled with a fixed seed).
        whitening: PCA-whiten descriptors, fitted on the database.
        compute_dtype: "float32" or "bfloat16" (network under autocast + channels-last, and the
            correlation; LM and PnP stay float32/float64). bfloat16 runs only where the hardware
            computes it natively; elsewhere the localizer warns and runs float32
            (``dran_lightning.hardware``, override ``DRAN_BF16=0|1``).
        match_screen: how the float32 correlation is screened (the matches are the plain
            float32 product's either way, ``matching``): "auto" (the fastest on this hardware,
            ``matching.resolve_screen``), "subspace" (a product in the rows' leading principal
            directions, bounded by the residuals; "subspace_bf16": that product in bf16),
            "bfloat16" (the full bf16 product with its rounding bound) or "none" (the plain
            product). The bf16 screens are fast only where bf16 is native.
        match_chunk_bytes: bound on the similarity block held at once.
    """

    mode: Mode = "full"
    retrieval_top_k: int = 5
    retrieval_filter: str | None = None
    num_candidates: int = 5
    ratio_factor: float = 0.12
    ratio: float = 0.9
    center_hypercolumns: bool = True
    unique_cells: bool = True
    pnp_max_error: float = 12.0
    pnp_min_matches: int = 12
    pnp_min_inliers: int = 12
    pnp_min_inlier_ratio: float = 0.1
    refine_candidates: int = 1
    prior_candidates: int = 2
    lm_iters: int = 100
    lm_damping: float | None = None
    light_points: int = 512
    whitening: bool = False
    compute_dtype: ComputeDtype = "float32"
    match_screen: Literal["auto", Screen] = "auto"
    match_chunk_bytes: int = 128 * 2**20

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.compute_dtype not in get_args(ComputeDtype):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype}")
        if self.match_screen not in ("auto", *SCREENS):
            raise ValueError(
                f"match_screen must be auto or one of {SCREENS}: {self.match_screen!r}"
            )
        if self.retrieval_filter is not None:
            try:
                re.compile(self.retrieval_filter)
            except re.error as err:
                raise ValueError(f"retrieval_filter {self.retrieval_filter!r}: {err}") from None
        for name in (
            "retrieval_top_k", "num_candidates", "refine_candidates", "prior_candidates", "lm_iters"
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def hypercolumn(self) -> str:
        return "light" if self.mode == "light" else "full"

    @property
    def levels(self) -> tuple[int, ...]:
        return (1, 0) if self.mode == "light" else (2, 1, 0)

    @property
    def torch_dtype(self) -> torch.dtype | None:
        return torch.bfloat16 if self.compute_dtype == "bfloat16" else None


#: Named sets of option values (fields of :class:`LocalizerOptions` and of the database's
#: ``DatabaseOptions``), for ``--preset`` and :func:`preset_options`. ``ours`` is the defaults.
PRESETS: dict[str, dict[str, Any]] = {"ours": {}}


def preset_options(name: str, **changes) -> LocalizerOptions:
    """The :class:`LocalizerOptions` of preset ``name`` (its localizer fields), with ``changes``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {tuple(PRESETS)}")
    fields = LocalizerOptions.__dataclass_fields__
    values = {k: v for k, v in PRESETS[name].items() if k in fields}
    return LocalizerOptions(**{**values, **changes})
