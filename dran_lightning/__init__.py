"""dran-lightning: DRAN visual localization with Kornia and PyTorch Lightning."""

__version__ = "0.1.0"
