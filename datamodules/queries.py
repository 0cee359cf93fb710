"""``QueryListDataModule``: the queries of an hloc list for ``dran predict``.

Each item is one query, read from ``<images>/<name>``:
``{"index": int, "name": str, "image": (H, W, 3) float32 numpy RGB in [0, 1] or None,
"camera": {"model", "width", "height", "params"} (the list's COLMAP camera), "error": str}``
(plain data: Lightning moves batches with ``apply_to_collection``). An unreadable image gives
``image=None`` and the reason in ``error`` (the query is then reported failed, the run goes
on). Batches are lists of items (query sizes differ; the localizer resizes them itself).
"""

from __future__ import annotations

from pathlib import Path

import pytorch_lightning as pl
from torch.utils.data import DataLoader, Dataset

from dran_lightning.io.images import read_image
from dran_lightning.io.lists import QueryEntry, read_query_list


class QueryListDataset(Dataset):
    """Queries of a list, images read lazily."""

    def __init__(self, entries: list[QueryEntry], images: Path):
        self.entries, self.images = entries, Path(images)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> dict:
        entry = self.entries[index]
        image, error = None, ""
        try:
            image = read_image(self.images / entry.name)
        except (FileNotFoundError, ValueError) as err:
            error = str(err)
        camera = {"model": entry.model, "width": entry.width, "height": entry.height,
                  "params": list(entry.params)}  # fmt: skip
        return {
            "index": index,
            "name": entry.name,
            "image": image,
            "camera": camera,
            "error": error,
        }


def collate_queries(items: list[dict]) -> list[dict]:
    """Keep a batch as the list of its items (sizes differ)."""
    return list(items)


class QueryListDataModule(pl.LightningDataModule):
    """Query list ``name MODEL W H params...`` with images relative to ``images``.

    Args:
        queries: the query list file.
        images: the image root.
        batch_size: queries per ``predict_step``.
        num_workers: DataLoader workers reading images.
    """

    def __init__(self, queries: str, images: str, batch_size: int = 4, num_workers: int = 0):
        super().__init__()
        self.save_hyperparameters()
        self.queries, self.images = Path(queries), Path(images)
        self.batch_size, self.num_workers = batch_size, num_workers
        self.dataset: QueryListDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        if not self.images.is_dir():
            raise FileNotFoundError(f"query image root not found: {self.images}")
        self.dataset = QueryListDataset(read_query_list(self.queries), self.images)
        ranks = self.trainer.world_size if self.trainer is not None else 1
        if len(self.dataset) < ranks:
            # Lightning's prediction sampler gives every rank at least one query or stops
            raise ValueError(
                f"{self.queries}: {len(self.dataset)} queries for {ranks} processes; each "
                f"process needs one at least: run with at most {len(self.dataset)} devices"
            )

    def predict_dataloader(self) -> DataLoader:
        return DataLoader(
            self.dataset,
            batch_size=self.batch_size,
            shuffle=False,
            num_workers=self.num_workers,
            collate_fn=collate_queries,
        )
