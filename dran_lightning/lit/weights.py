"""Building the network of a LightningModule and loading DRAN checkpoint files into it."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

from ..models import DRAN, DRANConfig


def build_dran(trainable: str, network: DRANConfig) -> DRAN:
    """A :class:`DRAN` of ``network`` whose parameters whose names match the regular expression
    ``trainable`` (``re.search``) require grad; all others are frozen."""
    model = DRAN(network)
    pattern = re.compile(trainable)
    for name, param in model.named_parameters():
        param.requires_grad_(bool(pattern.search(name)))
    return model


def load_model_weights(model: DRAN, path: str | Path) -> dict:
    """Copy the weights of the DRAN checkpoint at ``path`` into ``model``; returns the localizer
    options the checkpoint records (``io.checkpoint.read_localizer_options``, ``{}`` if none).

    Any file ``io.checkpoint.load_dran`` reads works (our checkpoints, the retrieval stage's,
    ``dran import-weights`` output). The network architecture must match; the LM settings
    (``num_iters``, ``pad``) may differ.
    """
    from ..io.checkpoint import load_dran, read_localizer_options

    source = load_dran(path, map_location="cpu")
    if source.extractor.config != model.extractor.config:
        raise ValueError(
            f"checkpoint {path} holds a network with {source.extractor.config}; "
            f"the module expects {model.extractor.config}"
        )
    model.load_state_dict(source.state_dict())
    return read_localizer_options(path)


class CarriesLocalizerOptions:
    """For a LightningModule with ``init_from``: the localizer options the start checkpoint
    records (``self.localizer_options``, set by :meth:`init_weights`) go into every checkpoint
    it saves, in the ``dran_lightning`` block where ``io.checkpoint`` reads them, so a model
    fine-tuned from the embedded one localizes with the same options."""

    localizer_options: Mapping = MappingProxyType({})

    def init_weights(self, model: DRAN, path: str | Path) -> None:
        self.localizer_options = load_model_weights(model, path)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        from ..io.checkpoint import dran_block

        if self.localizer_options:
            checkpoint["dran_lightning"] = dran_block(
                localizer_options=dict(self.localizer_options)
            )

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        from ..io.checkpoint import localizer_options_of

        self.localizer_options = localizer_options_of(checkpoint)
