"""``DRANRetrievalModule``: the first stage, cirtorch-style retrieval training of encoder + GeM.

Batches are tuples ``{"images": (B, T, 3, H, W), "place": (B, T)}``: index 0 the query, 1 its
positive, the rest negatives. Hard negatives are mined per batch with the current model: every
image of the batch from another place is a candidate, and the ``num_negatives`` most similar
ones enter cirtorch's contrastive loss (margin 0.7 for GeM-VGG). The whole ``DRAN`` is kept (the
localization branch untouched), so the checkpoint initialises ``DRANLocalizationModule``
(``init_from``). With ``head_init="conv5"`` the localization head follows conv5 after every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import pytorch_lightning as pl
import torch

from ..models import DRANConfig
from .losses import contrastive_loss, hardest_negatives
from .metrics import PlaceRecall
from .weights import CarriesLocalizerOptions, build_dran

TRAINABLE = r"^extractor\.(encoder|embedding)\."


class DRANRetrievalModule(CarriesLocalizerOptions, pl.LightningModule):
    """Train the VGG16 encoder and GeM ``p`` with the contrastive loss and hard negatives.

    Args:
        network: the :class:`~dran_lightning.models.DRANConfig` (the localization branch is
            carried along untrained).
        lr: Adam learning rate of the encoder (cirtorch: 1e-6 when fine-tuning ImageNet VGG).
        pool_lr_scale: learning-rate factor of GeM ``p`` (cirtorch: 10).
        weight_decay: Adam weight decay of the encoder (cirtorch: 1e-6; 0 for ``p``).
        margin: contrastive margin.
        num_negatives: hard negatives per query in the loss.
        init_from: a DRAN checkpoint loaded at the start of ``fit``.
        trainable: regular expression selecting the trained parameters (``re.search``).
        recall_ks: validation recall@k values.
    """

    def __init__(
        self,
        network: DRANConfig = DRANConfig(),  # noqa: B008 (frozen: immutable)
        lr: float = 1e-6,
        pool_lr_scale: float = 10.0,
        weight_decay: float = 1e-6,
        margin: float = 0.7,
        num_negatives: int = 5,
        init_from: str | None = None,
        trainable: str = TRAINABLE,
        recall_ks: Sequence[int] = (1, 5),
    ):
        super().__init__()
        if num_negatives < 1 or margin <= 0 or lr <= 0:
            raise ValueError(
                f"expected num_negatives >= 1, margin > 0 and lr > 0; got {num_negatives}, "
                f"{margin}, {lr}"
            )
        network = DRANConfig.of(network)  # a mapping when loaded from a checkpoint
        self.save_hyperparameters(ignore=["network"])
        # the config as plain data: checkpoints hold no pickled classes
        self.save_hyperparameters({**self.hparams, "network": network.to_dict()})
        self.model = build_dran(trainable, network)
        self.val_recall = PlaceRecall(recall_ks)

    def setup(self, stage: str) -> None:
        if stage == "fit" and self.hparams.init_from:
            self.init_weights(self.model, self.hparams.init_from)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Global descriptors of (..., 3, H, W) images, (..., D) L2-normalised."""
        flat = images.flatten(0, -4)
        out = self.model.extractor(flat, outputs=("global",))
        return out.global_descriptor.unflatten(0, images.shape[:-3])

    @staticmethod
    def _check_batch(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        images, place = batch["images"], batch["place"]
        if images.ndim != 5 or images.shape[1] < 3 or place.shape != images.shape[:2]:
            raise ValueError(
                "retrieval batches need images (B, 2 + num_neg, 3, H, W) and place "
                f"(B, 2 + num_neg); got {tuple(images.shape)} and {tuple(place.shape)}"
            )
        return images, place

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        images, place = self._check_batch(batch)
        descriptors = self(images)  # (B, T, D)
        B, T, D = descriptors.shape
        query, positive = descriptors[:, 0], descriptors[:, 1]
        candidates, candidate_place = descriptors.reshape(B * T, D), place.reshape(B * T)
        valid = candidate_place[None] != place[:, :1]
        k = min(self.hparams.num_negatives, int(valid.sum(-1).min()))
        negatives = hardest_negatives(query.detach(), candidates.detach(), valid, k)
        others = torch.cat([positive[:, None], candidates[negatives]], 1)
        is_positive = torch.zeros(B, 1 + k, dtype=torch.bool, device=self.device)
        is_positive[:, 0] = True
        loss = contrastive_loss(query, others, is_positive, self.hparams.margin).mean()
        with torch.no_grad():
            gap = (query * positive).sum(-1) - (query[:, None] * candidates[negatives]).sum(-1)[
                :, 0
            ]
        self.log("train/loss", loss, batch_size=B, prog_bar=True)
        self.log("train/similarity_gap", gap.mean(), batch_size=B)
        self.log(
            "train/gem_p", self.model.extractor.embedding.pool.p.detach().squeeze(), batch_size=B
        )
        return loss

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        if self.hparams.network["head_init"] == "conv5":
            self.model.extractor.init_head_from_conv5()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        images, place = self._check_batch(batch)
        descriptors = self(images)
        self.val_recall.update(
            descriptors[:, 0], place[:, 0], descriptors[:, 1:].flatten(0, 1), place[:, 1:].flatten()
        )

    def on_validation_epoch_end(self) -> None:
        if self.val_recall.update_count == 0:
            return
        for k, recall in self.val_recall.compute().items():  # over every rank's tuples
            self.log(f"val/recall@{k}", recall, prog_bar=k == 1)
        self.val_recall.reset()

    def configure_optimizers(self) -> torch.optim.Optimizer:
        pool, others = [], []
        for name, param in self.model.named_parameters():
            if param.requires_grad:
                (pool if name.endswith("embedding.pool.p") else others).append(param)
        groups = [{"params": others, "weight_decay": self.hparams.weight_decay}]
        if pool:
            groups.append(
                {
                    "params": pool,
                    "lr": self.hparams.lr * self.hparams.pool_lr_scale,
                    "weight_decay": 0.0,
                }
            )
        return torch.optim.Adam(groups, lr=self.hparams.lr)
