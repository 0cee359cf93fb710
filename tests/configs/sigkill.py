"""A callback that kills its own process with SIGKILL after a given training step (for the
resume test: a real, unclean death at a known step)."""

import os
import signal

from pytorch_lightning import Callback


class SigkillAtStep(Callback):
    def __init__(self, step: int):
        self.step = step

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)
