"""Validation metrics as torchmetrics ``Metric`` objects: their states are gathered across DDP
ranks before ``compute``, so every rank logs the same value over all validation samples."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from .losses import PoseErrors, pose_recall, recall_at_k


class PlaceRecall(Metric):
    """Place-recognition recall@k of query descriptors against every database descriptor seen.

    Args:
        ks: the k of each recall@k.
    """

    full_state_update = False

    def __init__(self, ks: Sequence[int] = (1, 5)):
        super().__init__()
        self.ks = tuple(int(k) for k in ks)
        for name in ("query", "query_place", "db", "db_place"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(
        self,
        query: torch.Tensor,
        query_place: torch.Tensor,
        db: torch.Tensor,
        db_place: torch.Tensor,
    ) -> None:
        """query (Q, D), db (M, D) L2-normalised; query_place (Q,), db_place (M,) labels."""
        self.query.append(query)
        self.query_place.append(query_place)
        self.db.append(db)
        self.db_place.append(db_place)

    def compute(self) -> dict[int, torch.Tensor]:
        query, db = dim_zero_cat(self.query), dim_zero_cat(self.db)
        query_place, db_place = dim_zero_cat(self.query_place), dim_zero_cat(self.db_place)
        return {k: recall_at_k(query, db, query_place, db_place, k) for k in self.ks}


class PoseErrorSummary(Metric):
    """Medians of per-sample values and the pose recall of the rotation / translation errors.

    Args:
        keys: the per-sample values whose medians are reported.
        thresholds: (degrees, relative translation) pairs of the recall.
        rotation_key, translation_key: the keys of the errors the recall counts.
    """

    full_state_update = False

    def __init__(
        self,
        keys: Sequence[str],
        thresholds: Sequence[tuple[float, float]],
        rotation_key: str = "R_error",
        translation_key: str = "t_error",
    ):
        super().__init__()
        self.keys = tuple(dict.fromkeys([*keys, rotation_key, translation_key]))
        self.thresholds = [tuple(t) for t in thresholds]
        self.rotation_key, self.translation_key = rotation_key, translation_key
        for i in range(len(self.keys)):
            self.add_state(f"values_{i}", default=[], dist_reduce_fx="cat")

    def update(self, values: dict[str, torch.Tensor]) -> None:
        """values: per-sample tensors (B,) under (at least) every key."""
        for i, key in enumerate(self.keys):
            getattr(self, f"values_{i}").append(values[key].detach().float())

    def compute(self) -> dict[str, torch.Tensor]:
        """``median/<key>`` and ``recall/<deg>deg_<t>`` entries."""
        values = {k: dim_zero_cat(getattr(self, f"values_{i}")) for i, k in enumerate(self.keys)}
        out = {f"median/{key}": values[key].median() for key in self.keys}
        errors = PoseErrors(values[self.rotation_key], values[self.translation_key])
        for (deg, t), value in pose_recall(errors, self.thresholds).items():
            out[f"recall/{deg:g}deg_{t:g}"] = value
        return out
