"""Lightning callbacks: TensorBoard pictures of the training (``callbacks.tensorboard``, drawn
with ``dran_lightning.viz``) and the pose writer."""

from .tensorboard import LocalizationImageLogger

__all__ = ["LocalizationImageLogger"]
