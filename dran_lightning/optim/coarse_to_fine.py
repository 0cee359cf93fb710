"""Coarse-to-fine refinement over the pyramid levels (docs/reference.md §5.7)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from ..geometry import Pose
from .lm import LMLevel, LMResult

__all__ = ["coarse_to_fine"]


def coarse_to_fine(
    optimizers: nn.ModuleList | Sequence[nn.Module],
    levels: Sequence[LMLevel | None],
    T_init: Pose,
    levels_to_run: Sequence[int] = (2, 1, 0),
    detach_between: bool | None = None,
) -> list[LMResult]:
    """Run the levels in ``levels_to_run`` order, each starting from the previous result.

    Args:
        optimizers: one :class:`FeatureMetricLM` per level, index = level (0 = finest).
        levels: per-level inputs, index = level; levels not run may be None.
        T_init: initial poses, (B,).
        levels_to_run: level indices in execution order (coarse to fine).
        detach_between: detach the pose passed to the next level; None detaches iff the first
            optimizer run is in training mode (the reference's behaviour).

    Returns:
        one :class:`LMResult` per level run, in execution order. Each level reports its own
        status; a caller that needs all levels to succeed checks every result.
    """
    if not levels_to_run:
        raise ValueError("levels_to_run must name at least one level")
    for level in levels_to_run:
        if not 0 <= level < min(len(optimizers), len(levels)) or levels[level] is None:
            raise ValueError(
                f"level {level} has no optimizer or no inputs ({len(optimizers)} optimizers, "
                f"levels given: {[i for i, x in enumerate(levels) if x is not None]})"
            )
    if detach_between is None:
        detach_between = optimizers[levels_to_run[0]].training
    results, pose = [], T_init
    for level in levels_to_run:
        x = levels[level]
        result = optimizers[level](
            x.p3d, x.F_ref, x.W_ref, x.F_q, x.C_q, x.camera, pose, mask=x.mask
        )
        results.append(result)
        pose = result.pose.detach() if detach_between else result.pose
    return results
