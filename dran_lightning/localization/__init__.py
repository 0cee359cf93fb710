"""Localization: map database, retrieval, sparse-to-dense matching, PnP, LM refinement.

Entry point: :class:`Localizer` (``Localizer.from_checkpoint(path=None, device="cpu",
preset="ours", **options)``, then ``load_map(sfm, images)`` and ``localize`` / ``localize_list``);
the presets are ``options.PRESETS`` (ours and the reference's per benchmark).
"""

from .confidence import Confidence, ReliabilityRule
from .database import DatabaseOptions, MapDatabase
from .evaluation import DEFAULT_THRESHOLDS, Evaluation, evaluate_poses, pose_errors
from .localizer import Localizer
from .matching import SparseToDenseMatches, match_sparse_to_dense
from .options import MODES, PRESETS, LocalizerOptions, preset_options
from .pnp import PnPResult, estimate_pose_pnp
from .refine import Refinement, refine_pose
from .results import QueryDetails, QueryResult, QueryStatus, summarize

__all__ = [
    "DEFAULT_THRESHOLDS",
    "MODES",
    "PRESETS",
    "Confidence",
    "DatabaseOptions",
    "Evaluation",
    "Localizer",
    "LocalizerOptions",
    "MapDatabase",
    "PnPResult",
    "QueryDetails",
    "QueryResult",
    "QueryStatus",
    "Refinement",
    "ReliabilityRule",
    "SparseToDenseMatches",
    "estimate_pose_pnp",
    "evaluate_poses",
    "match_sparse_to_dense",
    "pose_errors",
    "preset_options",
    "refine_pose",
    "summarize",
]
