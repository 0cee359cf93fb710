"""Shared LightningDataModule plumbing: epoch-seeded dataloaders (the training one resumable
mid-epoch) and optional augmentation."""

from __future__ import annotations

import pytorch_lightning as pl
from torch.utils.data import DataLoader, Dataset

from .sampling import EpochSampler, ResumableDataLoader, photometric_augmentation


class EpochDataModule(pl.LightningDataModule):
    """Base of the datamodules: subclasses fill ``self.datasets[split]`` in ``setup``.

    Training loaders shuffle with an `EpochSampler` (new, deterministic items every epoch) and are
    resumable (`ResumableDataLoader`: a fit resumed from a mid-epoch checkpoint continues the epoch
    at the next batch); validation and test loaders keep their order. With ``augment``, the query
    images of training batches get a light photometric augmentation (kornia) after the transfer to
    the device, where it is cheapest; in the reference frame nothing changes (the augmentation is
    photometric only).

    Args:
        batch_size: samples per batch.
        num_workers: DataLoader worker processes (0 = in the main process).
        augment: photometric augmentation of training queries.
        augment_strength: its strength (1 = default ranges).
        seed: data seed; the same seed gives the same samples.
    """

    augment_key = ("query", "image")

    def __init__(
        self, batch_size: int, num_workers: int, augment: bool, augment_strength: float, seed: int
    ):
        super().__init__()
        if batch_size < 1 or num_workers < 0:
            raise ValueError(
                f"need batch_size >= 1 and num_workers >= 0, got {batch_size} and {num_workers}"
            )
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.augmentation = photometric_augmentation(augment_strength) if augment else None
        self.datasets: dict[str, Dataset] = {}

    def _loader(self, split: str, train: bool) -> DataLoader:
        if split not in self.datasets:
            raise RuntimeError(f"no {split} dataset: call setup() with the matching stage first")
        dataset = self.datasets[split]
        loader = ResumableDataLoader if train else DataLoader
        return loader(
            dataset,
            batch_size=self.batch_size,
            sampler=EpochSampler(len(dataset), shuffle=train, seed=self.seed),
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test" if "test" in self.datasets else "val", train=False)

    def on_after_batch_transfer(self, batch, dataloader_idx: int):
        trainer = self.trainer
        if self.augmentation is not None and trainer is not None and trainer.training:
            *path, key = self.augment_key
            container = batch
            for name in path:
                container = container[name]
            images = container[key]  # (B, 3, H, W) or (B, T, 3, H, W)
            flat = images.flatten(0, images.ndim - 4)
            container[key] = self.augmentation(flat).view_as(images)
        return batch
