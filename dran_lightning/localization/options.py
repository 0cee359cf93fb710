"""Options of the localization pipeline (the signature is the config)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from .matching import SCREENS, Screen

Mode = Literal["full", "R+A", "R+P", "light"]
MODES = ("full", "R+A", "R+P", "light")


@dataclass(frozen=True)
class LocalizerOptions:
    """Knobs of the pipeline (defaults: the reference's Aachen/CMU settings).

    Attributes:
        mode: "full" (R+P+A), "R+A", "R+P" or "light".
        retrieval_top_k: keyframes retrieved (reported); the first ``num_candidates`` are matched.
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
        refine_candidates: candidates (best inlier counts first) whose features the LM uses.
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
    num_candidates: int = 5
    ratio_factor: float = 0.12
    ratio: float = 0.9
    center_hypercolumns: bool = True
    unique_cells: bool = True
    pnp_max_error: float = 12.0
    pnp_min_matches: int = 12
    pnp_min_inliers: int = 12
    refine_candidates: int = 1
    lm_iters: int = 100
    lm_damping: float | None = None
    light_points: int = 512
    whitening: bool = False
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    match_screen: Screen | Literal["auto"] = "auto"
    match_chunk_bytes: int = 128 * 2**20

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype}")
        if self.match_screen not in ("auto", *SCREENS):
            raise ValueError(
                f"match_screen must be auto or one of {SCREENS}: {self.match_screen!r}"
            )
        for name in ("retrieval_top_k", "num_candidates", "refine_candidates", "lm_iters"):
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
