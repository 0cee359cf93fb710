"""Building the network of a LightningModule and loading DRAN checkpoint files into it."""

from __future__ import annotations

import re
from pathlib import Path

from ..models import DRAN, DRANConfig


def build_dran(trainable: str, network: DRANConfig) -> DRAN:
    """A :class:`DRAN` of ``network`` whose parameters whose names match the regular expression
    ``trainable`` (``re.search``) require grad; all others are frozen."""
    model = DRAN(network)
    pattern = re.compile(trainable)
    for name, param in model.named_parameters():
        param.requires_grad_(bool(pattern.search(name)))
    return model


def load_model_weights(model: DRAN, path: str | Path) -> None:
    """Copy the weights of the DRAN checkpoint at ``path`` into ``model``.

    Any file ``io.checkpoint.load_dran`` reads works (our checkpoints, the retrieval stage's,
    ``dran import-weights`` output). The network architecture must match; the LM settings
    (``num_iters``, ``pad``) may differ.
    """
    from ..io.checkpoint import load_dran

    source = load_dran(path, map_location="cpu")
    if source.extractor.config != model.extractor.config:
        raise ValueError(
            f"checkpoint {path} holds a network with {source.extractor.config}; "
            f"the module expects {model.extractor.config}"
        )
    model.load_state_dict(source.state_dict())
