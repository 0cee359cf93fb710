"""The typed values the :class:`~dran_lightning.localization.localizer.Localizer` passes between
its stages, for one query: prepare -> :class:`PreparedQuery`, network -> :class:`QueryMaps`,
retrieval -> :class:`Retrieval`; the matches a refined pose is checked against,
:class:`Evidence`; and what a mode runs, :class:`ModePlan` (the mode string is validated once,
by ``LocalizerOptions``, and read as this plan everywhere after).

A query's prior pose is ``Pose | None``: None is "no prior given". A query list with priors
(``priors`` mapping) that lacks a query fails that query (:func:`listed_prior`); a prior from which
no keyframe is found is given and is the fallback start (status ``prior_only``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from dran_lightning.geometry import Camera, Pose

from .options import Mode
from .results import QueryStatus


@dataclass(frozen=True)
class PreparedQuery:
    """A query ready for the network: name, ``(3, H, W)`` image, its camera, preparation seconds,
    and what the caller knows: keyframe ``candidates`` (indices, best first: retrieval skipped)
    or a ``prior`` world-to-query pose (its nearest keyframes replace the retrieval)."""

    name: str
    image: torch.Tensor
    camera: Camera
    seconds: float
    candidates: tuple[int, ...] | None = None
    prior: Pose | None = None


@dataclass(frozen=True)
class QueryMaps:
    """The network outputs of one query: global descriptor ``(D,)``, hypercolumn ``(C, h, w)``,
    features ``(C_l, H_l, W_l)`` and confidences ``(1, H_l, W_l)`` per level, fine to coarse."""

    global_descriptor: torch.Tensor
    hypercolumn: torch.Tensor
    features: tuple[torch.Tensor, ...]
    confidences: tuple[torch.Tensor, ...]


@dataclass(frozen=True)
class Retrieval:
    """The top-K keyframe indices in retrieval's order (by descriptor similarity, a shortlist
    re-ranked by its local score) with their descriptor similarities, and the first N of them,
    the candidates re-ranked by matching and PnP."""

    keyframes: tuple[int, ...]
    scores: tuple[float, ...]
    candidates: tuple[int, ...]
    seconds: float


#: The retrieval of a query whose candidates come from its prior pose: none ran.
NO_RETRIEVAL = Retrieval((), (), (), 0.0)

#: Sparse matches ``(p2d (M, 2), p3d (M, 3))``.
Matches = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class Evidence:
    """The sparse matches a refined pose is checked against (``checks.refinement_problem``).

    Attributes:
        inliers: the winning PnP's inlier matches (from a PnP start), else None.
        start: the PnP pose they gave, else None.
        support: per keyframe, its matches (from the fallback start: every re-ranked
            candidate's, or in mode R+A the refined keyframes'), else None.
    """

    inliers: Matches | None = None
    start: Pose | None = None
    support: Sequence[Matches] | None = None


@dataclass(frozen=True)
class Start:
    """Where the refinement of a query starts: the pose, the status a pose from it has
    (``pnp_only``, ``retrieval_only`` or ``prior_only``), and why it is not a PnP pose ("" when
    it is)."""

    pose: Pose
    status: QueryStatus
    message: str = ""


@dataclass(frozen=True)
class ModePlan:
    """What a mode runs.

    Attributes:
        mode: the mode (``LocalizerOptions.mode``).
        reranks: match the candidates and run PnP (all but R+A).
        refines: run the LM (all but R+P).
        light: light hypercolumns, ``light_points`` points per candidate, the two finest levels.
    """

    mode: Mode
    reranks: bool
    refines: bool
    light: bool

    @classmethod
    def of(cls, mode: Mode) -> ModePlan:
        """The plan of a mode that ``LocalizerOptions`` accepted."""
        return _PLANS[mode]


_PLANS: dict[str, ModePlan] = {
    "full": ModePlan("full", reranks=True, refines=True, light=False),
    "R+A": ModePlan("R+A", reranks=False, refines=True, light=False),
    "R+P": ModePlan("R+P", reranks=True, refines=False, light=False),
    "light": ModePlan("light", reranks=True, refines=True, light=True),
}


def listed_prior(priors: Mapping[str, Pose | None] | None, name: str) -> Pose | None:
    """The prior pose of query ``name`` from a list's ``priors`` (None: the list has none, and
    neither has the query). A query that ``priors`` leaves out is an error: priors were asked
    for and this one is absent."""
    if priors is None:
        return None
    if name not in priors:
        raise ValueError("no prior pose given for this query")
    return priors[name]
