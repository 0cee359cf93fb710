"""The DRAN network: VGG16 encoder, GeM retrieval head, localization head, U-Net decoder."""

from .dran import DRAN, DRANConfig
from .dran_net import MULTISCALE, OUTPUT_NAMES, DRANNet, NetOutput, check_image
from .hypercolumn import build_hypercolumn, hypercolumn_channels
from .retrieval import (
    GeM,
    RetrievalHead,
    apply_whitening,
    fit_pca_lw,
    fit_pca_whitening,
    l2n,
    whitening_from_lw,
)

__all__ = [
    "DRAN",
    "MULTISCALE",
    "OUTPUT_NAMES",
    "DRANConfig",
    "DRANNet",
    "GeM",
    "NetOutput",
    "RetrievalHead",
    "apply_whitening",
    "build_hypercolumn",
    "check_image",
    "fit_pca_lw",
    "fit_pca_whitening",
    "hypercolumn_channels",
    "l2n",
    "whitening_from_lw",
]
