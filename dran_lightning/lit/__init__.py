"""LightningModules: localization training (through the unrolled LM) and retrieval training."""

from .localization import DRANLocalizationModule
from .retrieval import DRANRetrievalModule

__all__ = ["DRANLocalizationModule", "DRANRetrievalModule"]
