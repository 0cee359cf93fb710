"""``LocalizationPredictModule``: the localization pipeline as a LightningModule for
``dran predict --config configs/localize_predict.yaml``.

The map database is built (or validated) by rank 0 in ``setup`` and opened by the other ranks
after a barrier; each ``predict_step`` localizes the batch's queries (``datamodules.queries``) and
returns one plain record per query (``QueryResult.to_record()`` plus the query's ``index``),
which ``callbacks.pose_writer.PoseWriter`` gathers into one ``POSES.txt``. Lightning's
distributed strategies spread the queries over devices and nodes.
"""

from __future__ import annotations

from typing import Literal

import pytorch_lightning as pl

from dran_lightning.io.checkpoint import load_dran
from dran_lightning.io.lists import QueryEntry
from dran_lightning.localization import Localizer, LocalizerOptions, QueryResult


class LocalizationPredictModule(pl.LightningModule):
    """Localize queries in a COLMAP map.

    Args:
        sfm: COLMAP model directory; images: its image root.
        checkpoint: dran_lightning checkpoint; None = the embedded default weights.
        database: map cache file; None = ``MapDatabase.default_path(sfm, images, kind)``.
        rebuild_database: rebuild a cache made with other weights.
        mode, retrieval_top_k, num_candidates, lm_iters, compute_dtype, whitening: see
            :class:`~dran_lightning.localization.LocalizerOptions`.
        resize_max: longer image side before the network.
    """

    def __init__(
        self,
        sfm: str,
        images: str,
        checkpoint: str | None = None,
        database: str | None = None,
        rebuild_database: bool = False,
        mode: Literal["full", "R+A", "R+P", "light"] = "full",
        retrieval_top_k: int = 5,
        num_candidates: int = 5,
        lm_iters: int = 100,
        compute_dtype: Literal["float32", "bfloat16"] = "float32",
        whitening: bool = False,
        resize_max: int | None = 1024,
    ):
        super().__init__()
        self.save_hyperparameters()
        options = LocalizerOptions(
            mode=mode, retrieval_top_k=retrieval_top_k, num_candidates=num_candidates,
            lm_iters=lm_iters, compute_dtype=compute_dtype, whitening=whitening,
        )  # fmt: skip
        self.model = load_dran(checkpoint)
        self.options = options
        self.localizer: Localizer | None = None

    def _load_map(self, device, progress: bool) -> Localizer:
        hp = self.hparams
        localizer = Localizer(self.model, self.options, device)
        localizer.load_map(
            hp.sfm, hp.images, hp.database, rebuild=hp.rebuild_database, progress=progress,
            resize_max=hp.resize_max,
        )  # fmt: skip
        return localizer

    def setup(self, stage: str) -> None:
        """Rank 0 builds (or validates) the map database on its device; the others wait."""
        if self.global_rank == 0:
            self._load_map(self.trainer.strategy.root_device, progress=True)
        self.trainer.strategy.barrier("dran-map-database")

    def on_predict_start(self) -> None:
        self.localizer = self._load_map(self.device, progress=False)

    def predict_step(self, batch: list[dict], batch_idx: int = 0) -> list[dict]:
        out = []
        for item in batch:
            if item["image"] is None:
                result = QueryResult(item["name"], "failed", None, message=item["error"])
            else:
                try:
                    camera = QueryEntry(item["name"], **item["camera"]).camera()
                    result = self.localizer.localize(item["image"], camera, item["name"])
                except ValueError as err:  # e.g. image size different from the listed camera
                    result = QueryResult(item["name"], "failed", None, message=str(err))
            out.append({"index": item["index"], **result.to_record()})
        return out
