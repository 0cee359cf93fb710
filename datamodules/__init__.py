"""Training data: the embedded procedural world, MegaDepth and Extended CMU Seasons, and the
two-view / retrieval sampling they share. Batch layouts are documented in `datamodules.sampling`
(pairs) and `SyntheticRetrievalDataModule` (tuples)."""

from .megadepth import MegaDepthDataModule, preprocess_megadepth
from .synthetic.datamodule import SyntheticPairsDataModule, SyntheticRetrievalDataModule

__all__ = [
    "MegaDepthDataModule",
    "SyntheticPairsDataModule",
    "SyntheticRetrievalDataModule",
    "preprocess_megadepth",
]
