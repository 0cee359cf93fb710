"""The map's retrieval index: what a query's global descriptor is compared with.

:meth:`RetrievalIndex.of` derives it once per map from the database and the options: the
whitening of ``LocalizerOptions.whitening`` (:func:`whitening_of`), the whitened database
descriptors and the keyframes that ``retrieval_filter`` allows. :meth:`RetrievalIndex.retrieve`
ranks the keyframes by the dot product of the whitened descriptors, re-ranks a
``retrieval_shortlist`` by its local scores (``retrieval.ShortlistIndex``) and returns the
query's :class:`~.stages.Retrieval`.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from dran_lightning.models import apply_whitening, fit_pca_whitening

from .database import MapDatabase
from .options import AUTO_PCA_KEYFRAMES, LocalizerOptions
from .retrieval import ShortlistIndex, kept_beside
from .stages import Retrieval

#: A whitening: weight ``(D_out, D)`` and bias ``(D_out,)``.
Whitening = tuple[torch.Tensor, torch.Tensor]


def fitted_pca(descriptors: torch.Tensor, shrinkage: float, database: Path | None) -> Whitening:
    """``fit_pca_whitening(descriptors, shrinkage=shrinkage)``, kept beside the ``database``
    file (``<database>.pca.pt``, fitted again when the file's size or time, the shrinkage or
    the descriptors' shape changes): on 5,000 keyframes of 2,048 dimensions the fit takes about
    2 s, reading it back a few milliseconds. ``database`` None: fitted, not kept."""
    if database is None:
        return fit_pca_whitening(descriptors, shrinkage=shrinkage)

    def fit() -> dict:
        weight, bias = fit_pca_whitening(descriptors, shrinkage=shrinkage)
        return {"weight": weight.cpu(), "bias": bias.cpu()}

    key = [float(shrinkage), *descriptors.shape]
    saved = kept_beside(database, ".pca.pt", key, fit, "PCA whitening")
    return saved["weight"], saved["bias"]


def whitening_of(
    descriptors: torch.Tensor,
    options: LocalizerOptions,
    lw_file: Whitening | None,
    device: torch.device | str,
    database: Path | None = None,
) -> Whitening | None:
    """The ``options.whitening`` of ``(M, D)`` database descriptors on ``device``, None for
    "none" ("auto": see ``LocalizerOptions``); ``lw_file`` is the whitening read from
    ``options.whitening_file`` (used for "file"); a PCA is kept beside the ``database`` file
    (:func:`fitted_pca`)."""
    kind = options.whitening
    if kind == "auto":
        kind = "pca" if len(descriptors) >= AUTO_PCA_KEYFRAMES else "none"
    if kind == "none":
        return None
    if kind == "pca":
        if len(descriptors) < 2:
            raise ValueError(
                f"whitening 'pca' is learned on the map's descriptors: it needs at least 2 "
                f"keyframes, the map has {len(descriptors)}"
            )
        weight, bias = fitted_pca(descriptors, options.whitening_shrinkage, database)
    else:
        weight, bias = lw_file
        if weight.shape[1] != descriptors.shape[1]:
            raise ValueError(
                f"{options.whitening_file}: the whitening takes {weight.shape[1]}-"
                f"dimensional descriptors, the network's are {descriptors.shape[1]}-"
                "dimensional"
            )
    return weight.to(device), bias.to(device)


@dataclass(frozen=True, eq=False)
class RetrievalIndex:
    """The retrieval of one map under one set of options.

    Attributes:
        options: the localizer's options (``retrieval_top_k``, ``num_candidates``,
            ``retrieval_shortlist``).
        whitening: of the descriptors (:func:`whitening_of`), None without one.
        descriptors: ``(M, D_out)`` the database's global descriptors, whitened.
        allowed: ``(M,)`` bool, the keyframes ``retrieval_filter`` allows; None without a filter.
        num_allowed: how many keyframes retrieval may return.
        shortlist: the map's index that re-ranks ``retrieval_shortlist`` keyframes, None where
            the options re-rank none: a shortlist of at most ``num_candidates``, or mode R+A,
            which starts from the first candidate's pose (the score prefers a keyframe whose
            points the query sees, the descriptor the view most like the query's).
    """

    options: LocalizerOptions
    whitening: Whitening | None
    descriptors: torch.Tensor
    allowed: torch.Tensor | None
    num_allowed: int
    shortlist: ShortlistIndex | None

    @classmethod
    def of(
        cls,
        database: MapDatabase,
        options: LocalizerOptions,
        lw_file: Whitening | None,
        device: torch.device | str,
        progress: bool = False,
    ) -> RetrievalIndex:
        """The index of ``database``: the whitening first (its errors before the filter's),
        then the keyframes ``options.retrieval_filter`` allows (none is an error), then the
        shortlist index (``ShortlistIndex.of``, a progress bar when ``progress`` and built)."""
        descriptors = database.global_descriptors
        whitening = whitening_of(descriptors, options, lw_file, device, Path(database.path))
        if whitening is not None:
            descriptors = apply_whitening(descriptors, *whitening)
        allowed, num_allowed = None, len(database)
        pattern = options.retrieval_filter
        if pattern is not None:
            regex = re.compile(pattern)
            matches = [bool(regex.search(name)) for name in database.names]
            if not any(matches):
                raise ValueError(f"retrieval filter {pattern!r} matches no keyframe of the map")
            allowed, num_allowed = torch.tensor(matches, device=device), sum(matches)
        shortlist = None
        if options.retrieval_shortlist > options.num_candidates and options.mode != "R+A":
            shortlist = ShortlistIndex.of(database, progress)
        return cls(options, whitening, descriptors, allowed, num_allowed, shortlist)

    def whiten(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` descriptors whitened as the database's (unchanged without a whitening)."""
        return x if self.whitening is None else apply_whitening(x, *self.whitening)

    def retrieve(
        self,
        descriptor: torch.Tensor,
        hypercolumn: torch.Tensor,
        given: tuple[int, ...] | None = None,
    ) -> Retrieval:
        """The top keyframes by similarity to a query's ``(D,)`` global descriptor (among those
        the filter allows), the first ``retrieval_shortlist`` of them re-ranked against its
        ``(C, h, w)`` hypercolumn; or the ``given`` ones in their order. The first
        ``num_candidates`` are the candidates: a list of the retrieved keyframes given back
        (``--pairs``) makes the same ones."""
        opts, tic = self.options, time.perf_counter()
        scores = self.descriptors @ self.whiten(descriptor[None].float())[0]
        if given is not None:
            keyframes = list(given)
        else:
            if self.allowed is not None:
                scores = scores.masked_fill(~self.allowed, -torch.inf)
            wanted = max(opts.retrieval_top_k, opts.num_candidates, opts.retrieval_shortlist)
            keyframes = torch.topk(scores, min(wanted, self.num_allowed)).indices.tolist()
            if self.shortlist is not None:  # see retrieval.py
                head = self.shortlist.rerank(keyframes[: opts.retrieval_shortlist], hypercolumn)
                keyframes[: len(head)] = head
        shown = max(opts.retrieval_top_k, len(given or ()))
        return Retrieval(
            keyframes=tuple(keyframes[:shown]),
            scores=tuple(scores[keyframes[:shown]].tolist()),
            candidates=tuple(keyframes[: opts.num_candidates]),
            seconds=time.perf_counter() - tic,
        )
