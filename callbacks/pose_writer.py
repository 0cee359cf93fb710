"""``PoseWriter``: gather the predictions of ``LocalizationPredictModule`` into one POSES.txt.

Each rank writes its queries to ``<output>.rank<r>.jsonl``; after a barrier rank 0 merges them in
query-list order into ``<output>`` (``name qw qx qy qz tx ty tz``, world-to-camera, qw >= 0, one
line per query that has a pose), writes ``<output>.status.tsv`` (``name status inliers message``
for every query, failures included) and logs the summary by status.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from pytorch_lightning.callbacks import BasePredictionWriter

from dran_lightning.io.lists import write_poses
from dran_lightning.localization import summarize

logger = logging.getLogger(__name__)


class PoseWriter(BasePredictionWriter):
    """Write poses at the end of ``predict``.

    Args:
        output: the POSES.txt to write.
    """

    def __init__(self, output: str):
        super().__init__(write_interval="batch")
        self.output = Path(output)
        self.summary = ""
        self._records: list[dict] = []

    def _part(self, rank: int) -> Path:
        return self.output.with_name(f"{self.output.name}.rank{rank}.jsonl")

    def on_predict_epoch_start(self, trainer, pl_module) -> None:
        self._records = []

    def write_on_batch_end(
        self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0
    ) -> None:
        self._records.extend(prediction)

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        self.output.parent.mkdir(parents=True, exist_ok=True)
        with open(self._part(trainer.global_rank), "w", encoding="utf-8") as f:
            f.writelines(json.dumps(record) + "\n" for record in self._records)
        trainer.strategy.barrier("dran-pose-writer")
        if trainer.global_rank == 0:
            self._merge(trainer.world_size)
        trainer.strategy.barrier("dran-pose-writer-done")

    def _merge(self, world_size: int) -> None:
        records = {}
        for rank in range(world_size):
            part = self._part(rank)
            for line in part.read_text(encoding="utf-8").splitlines():
                record = json.loads(line)
                records[record["index"]] = record  # a DistributedSampler may repeat a query
            part.unlink()
        ordered = [records[i] for i in sorted(records)]
        poses = {
            r["name"]: (np.array(r["qvec"]), np.array(r["tvec"])) for r in ordered if r["qvec"]
        }
        write_poses(self.output, poses)
        lines = [f"{r['name']}\t{r['status']}\t{r['num_inliers']}\t{r['message']}" for r in ordered]
        self.output.with_name(self.output.name + ".status.tsv").write_text(
            "".join(line + "\n" for line in lines), encoding="utf-8"
        )
        self.summary = summarize(ordered)
        logger.info("%s; wrote %d poses to %s", self.summary, len(poses), self.output)
