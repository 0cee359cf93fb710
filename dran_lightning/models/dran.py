"""``DRAN``: the reference ``TwoViewRefiner`` layout (``extractor`` + 3 per-level optimizers).

Its ``state_dict`` is exactly a DRAN ``checkpoint_best.tar['model']`` (spec 2.9): ``extractor.*``
(the :class:`DRANNet`) and ``optimizer.{0,1,2}.dampingnet.const`` (index = level, 0 = stride 1).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from dran_lightning.optim import FeatureMetricLM

from .dran_net import DRANNet, HeadInit

NUM_LEVELS = 3


class DRAN(nn.Module):
    """The DRAN network plus one ``FeatureMetricLM`` per level.

    Args:
        width, head_init, output_dims, decoder_dims, whitening_dim: see :class:`DRANNet`.
        num_iters: LM iterations per level.
        pad: interpolation border (pixels) of the LM (2 for the MegaDepth model, 3 for CMU).
    """

    def __init__(
        self,
        width: float = 1.0,
        head_init: HeadInit = "random",
        output_dims: Sequence[int] = (32, 128, 128),
        decoder_dims: Sequence[int] = (64, 64, 64, 32),
        whitening_dim: int = 0,
        num_iters: int = 15,
        pad: int = 2,
    ):
        super().__init__()
        self.num_iters = int(num_iters)
        self.pad = int(pad)
        self.extractor = DRANNet(width, head_init, output_dims, decoder_dims, whitening_dim)
        self.optimizer = nn.ModuleList(
            FeatureMetricLM(num_iters=self.num_iters, pad=self.pad) for _ in range(NUM_LEVELS)
        )

    @property
    def config(self) -> dict:
        """Constructor kwargs (primitives) that rebuild this model: ``DRAN(**model.config)``."""
        return {**self.extractor.config, "num_iters": self.num_iters, "pad": self.pad}
