"""Training data: views of the procedural world (`dran_lightning.world`), MegaDepth, Extended CMU
Seasons and any COLMAP model with its images, and the two-view / retrieval sampling they share.
Batch layouts are documented in `datamodules.sampling` (pairs) and `SyntheticRetrievalDataModule`
(tuples)."""

from .cmu import CMUDataModule, preprocess_cmu
from .colmap import ColmapPairsDataModule, ColmapRetrievalDataModule
from .megadepth import MegaDepthDataModule, preprocess_megadepth
from .synthetic.datamodule import SyntheticPairsDataModule, SyntheticRetrievalDataModule

__all__ = [
    "CMUDataModule",
    "ColmapPairsDataModule",
    "ColmapRetrievalDataModule",
    "MegaDepthDataModule",
    "SyntheticPairsDataModule",
    "SyntheticRetrievalDataModule",
    "preprocess_cmu",
    "preprocess_megadepth",
]
