"""Pose accuracy: errors against ground truth, recall at thresholds, per condition.

Errors follow the visuallocalization.net / PixLoc definition: translation error is the distance
between camera centres ``|| -R_gt^T t_gt + R^T t ||`` and rotation error the angle of
``R_gt^T R``. A query without an estimated pose counts as a failure (infinite error). The
condition of a query is the directory part of its name (``query/night`` for
``query/night/0003.png``).
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dran_lightning.geometry import Pose
from dran_lightning.io.lists import condition_of

logger = logging.getLogger(__name__)

DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
ALL = "all"


def rotation_matrices(qvec_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` float64 from quaternions ``(N, 4)`` (w, x, y, z)."""
    q = torch.as_tensor(np.asarray(qvec_wxyz, dtype=np.float64))
    return Pose.from_colmap(q, torch.zeros(*q.shape[:-1], 3, dtype=q.dtype)).R.numpy()


def pose_errors(
    R_gt: np.ndarray, t_gt: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Translation (model units) and rotation (degrees) errors of world-to-camera poses.

    Args:
        R_gt, R: ``(N, 3, 3)``; t_gt, t: ``(N, 3)``.

    Returns:
        ``(dt (N,), dR_deg (N,))``.
    """
    c_gt = -np.einsum("nji,nj->ni", R_gt, t_gt)
    c = -np.einsum("nji,nj->ni", R, t)
    dt = np.linalg.norm(c_gt - c, axis=-1)
    cos = (np.einsum("nji,nji->n", R_gt, R) - 1.0) / 2.0
    dR = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return dt, dR


@dataclass(frozen=True)
class ConditionStats:
    """Accuracy of one group of queries.

    Attributes:
        num_queries: queries in the group (those with ground truth).
        num_missing: of them, without an estimated pose.
        recall: fraction within each threshold pair, in the order of ``Evaluation.thresholds``.
        median_t, median_R: median translation (model units) and rotation (degrees) errors,
            missing poses counted as infinite.
    """

    num_queries: int
    num_missing: int
    recall: tuple[float, ...]
    median_t: float
    median_R: float


@dataclass(frozen=True)
class Evaluation:
    """Per-query errors and statistics: ``stats[ALL]`` covers every query, and with several
    conditions each has its own entry."""

    thresholds: tuple[tuple[float, float], ...]
    errors: dict[str, tuple[float, float]]
    stats: dict[str, ConditionStats]

    def format(self, title: str = "") -> str:
        """A fixed-width text table, one row per condition."""
        heads = [f"{t:.3g}m,{r:.3g}deg" for t, r in self.thresholds]
        width = max([len(c) for c in self.stats] + [9])
        lines = [title] if title else []
        lines.append(
            f"{'condition':<{width}} {'n':>5} "
            + " ".join(f"{h:>12}" for h in heads)
            + f" {'med t':>9} {'med R':>8}"
        )
        for cond, s in self.stats.items():
            lines.append(
                f"{cond:<{width}} {s.num_queries:>5} "
                + " ".join(f"{100 * r:>11.1f}%" for r in s.recall)
                + f" {s.median_t:>9.3f} {s.median_R:>8.2f}"
            )
        return "\n".join(lines)


def _warn_unmatched(names: list[str], estimates: Mapping, index: Mapping, found: int) -> None:
    """Warn when no pose was estimated, or when ``found`` of the estimates are not all."""
    if not estimates:
        logger.warning("no estimated pose: all %d queries count as failed", len(names))
    elif found < len(estimates):
        extra = next(n for n in estimates if n not in index)
        logger.warning(
            "%d estimated poses have no ground truth and are ignored (e.g. %r)",
            len(estimates) - found,
            extra,
        )


def evaluate_poses(
    gt: Mapping[str, tuple[np.ndarray, np.ndarray]],
    estimates: Mapping[str, tuple[np.ndarray, np.ndarray]],
    thresholds: Sequence[tuple[float, float]] = DEFAULT_THRESHOLDS,
) -> Evaluation:
    """Compare estimated poses with ground truth (both ``{name: (qvec_wxyz, tvec)}``).

    Every ground-truth query is evaluated; a missing estimate is a failure. Estimates of names
    without ground truth are ignored, with a warning; no estimate at all is warned about too.

    Raises:
        ValueError: empty ground truth, thresholds that are not finite positive pairs, or
            estimates none of which has a name of the ground truth (mismatched name prefixes:
            a recall of 0 would say nothing about the poses).
    """
    if not gt:
        raise ValueError("the ground truth has no poses")
    thresholds = tuple((float(t), float(r)) for t, r in thresholds)
    if not thresholds or not all(0 < v < np.inf for pair in thresholds for v in pair):
        raise ValueError(
            f"thresholds must be finite positive (meters, degrees) pairs, got {thresholds}"
        )
    names = list(gt)
    index = {name: i for i, name in enumerate(names)}
    found = [(index[n], pose) for n, pose in estimates.items() if n in index]
    if estimates and not found:
        extra = next(iter(estimates))
        raise ValueError(
            f"none of the {len(estimates)} estimated poses has a name of the ground truth "
            f"(estimates e.g. {extra!r}, ground truth e.g. {names[0]!r}): the names must "
            "be the same image paths"
        )
    _warn_unmatched(names, estimates, index, len(found))
    dt = np.full(len(names), np.inf)
    dR = np.full(len(names), 180.0)
    missing = np.ones(len(names), bool)
    if found:
        idx = np.fromiter((i for i, _ in found), dtype=np.int64, count=len(found))
        poses = [gt[names[i]] for i in idx] + [pose for _, pose in found]
        R = rotation_matrices(np.array([q for q, _ in poses], dtype=np.float64))
        t = np.array([t for _, t in poses], dtype=np.float64)
        n = len(idx)
        dt[idx], dR[idx] = pose_errors(R[:n], t[:n], R[n:], t[n:])
        missing[idx] = False
    stats = {ALL: _group_stats(dt, dR, missing, thresholds)}
    groups, inverse = np.unique([condition_of(n) for n in names], return_inverse=True)
    if len(groups) > 1:
        order = np.argsort(inverse, kind="stable")  # the queries of each condition contiguous
        bounds = np.searchsorted(inverse[order], np.arange(len(groups) + 1))
        for g, cond in enumerate(groups.tolist()):
            sel = order[bounds[g] : bounds[g + 1]]
            stats[cond] = _group_stats(dt[sel], dR[sel], missing[sel], thresholds)
    errors = dict(zip(names, zip(dt.tolist(), dR.tolist())))
    return Evaluation(thresholds=thresholds, errors=errors, stats=stats)


def _group_stats(
    dt: np.ndarray, dR: np.ndarray, missing: np.ndarray, thresholds: Sequence[tuple[float, float]]
) -> ConditionStats:
    """The :class:`ConditionStats` of one group's errors ``dt, dR, missing: (n,)``."""
    return ConditionStats(
        num_queries=len(dt),
        num_missing=int(missing.sum()),
        recall=tuple(float(np.mean((dt <= t) & (dR <= r))) for t, r in thresholds),
        median_t=float(np.median(dt)),
        median_R=float(np.median(dR)),
    )


@dataclass(frozen=True)
class SubsetStats:
    """Accuracy of the queries a filter kept (e.g. the reliable ones), in one group.

    Attributes:
        num_queries: queries in the group; num_kept: of them, kept.
        recall: fraction of the kept queries within each threshold pair (nan when none is kept).
        kept_correct: per threshold pair, the fraction of the group's queries within it that
            were kept (nan when none is within it).
    """

    num_queries: int
    num_kept: int
    recall: tuple[float, ...]
    kept_correct: tuple[float, ...]

    @property
    def kept(self) -> float:
        """The share of the group's queries kept."""
        return self.num_kept / self.num_queries if self.num_queries else float("nan")


def evaluate_subset(evaluation: Evaluation, kept: Collection[str]) -> dict[str, SubsetStats]:
    """Recall over the queries of ``evaluation`` named in ``kept``, per group of its ``stats``
    (``ALL`` and each condition); names of ``kept`` without ground truth are ignored."""
    kept = set(kept)
    out = {}
    for group in evaluation.stats:
        names = [n for n in evaluation.errors if group == ALL or condition_of(n) == group]
        errors = np.array([evaluation.errors[n] for n in names], dtype=float).reshape(-1, 2)
        chosen = np.array([n in kept for n in names], dtype=bool)
        recall, kept_correct = [], []
        for t, r in evaluation.thresholds:
            correct = (errors[:, 0] <= t) & (errors[:, 1] <= r)
            recall.append(float(correct[chosen].mean()) if chosen.any() else float("nan"))
            kept_correct.append(float(chosen[correct].mean()) if correct.any() else float("nan"))
        out[group] = SubsetStats(len(names), int(chosen.sum()), tuple(recall), tuple(kept_correct))
    return out


def format_subset(
    stats: Mapping[str, SubsetStats], thresholds: Sequence[tuple[float, float]], title: str = ""
) -> str:
    """A fixed-width table of :func:`evaluate_subset`: per group the queries kept (share) and,
    per threshold pair, the recall over them and the share of the correct queries kept."""
    heads = [f"{t:.3g}m,{r:.3g}deg" for t, r in thresholds]
    width = max([len(c) for c in stats] + [9])
    lines = [title] if title else []
    lines.append(
        f"{'condition':<{width}} {'kept':>12} "
        + " ".join(f"{h + ' recall / of correct':>30}" for h in heads)
    )
    for group, s in stats.items():
        kept = f"{s.num_kept}/{s.num_queries} {100 * s.kept:3.0f}%"
        cells = [
            f"{100 * r:>14.1f}% / {100 * k:>5.1f}% kept" for r, k in zip(s.recall, s.kept_correct)
        ]
        lines.append(f"{group:<{width}} {kept:>12} " + " ".join(f"{c:>30}" for c in cells))
    return "\n".join(lines)
