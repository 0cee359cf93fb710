"""Lightning callbacks: TensorBoard pictures of the training (``callbacks.tensorboard``), the pure
drawing functions behind them (``callbacks.drawing``, reused by the demo) and the pose writer."""

from .tensorboard import LocalizationImageLogger

__all__ = ["LocalizationImageLogger"]
