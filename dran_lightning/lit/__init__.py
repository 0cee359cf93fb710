"""LightningModules: localization training (through the unrolled LM), retrieval training, and the
localization pipeline for ``dran predict``."""

from .localization_module import DRANLocalizationModule
from .predict_module import LocalizationPredictModule
from .retrieval_module import DRANRetrievalModule

__all__ = ["DRANLocalizationModule", "DRANRetrievalModule", "LocalizationPredictModule"]
