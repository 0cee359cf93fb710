"""Pictures: of a localization run (``viz.run``), of training (``viz.figures``, for TensorBoard),
and the array helpers behind them (``viz.images``).

``viz.images`` needs OpenCV and numpy only; ``viz.figures`` and ``viz.run`` draw with matplotlib,
the ``[viz]`` extra, imported when a figure is made. This module itself imports nothing heavy,
so that a command line can check for the extra before any work starts.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

EXTRA = "pip install 'dran-lightning[viz]'"


def require_matplotlib() -> None:
    """Raise ``ImportError`` naming the extra when matplotlib is not installed."""
    if importlib.util.find_spec("matplotlib") is None:
        raise ImportError(f"pictures need matplotlib, the [viz] extra: {EXTRA}")


def pictures_folder(value: str) -> Path:
    """``argparse`` type of a pictures folder: refuses at parse time when the extra is missing."""
    try:
        require_matplotlib()
    except ImportError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return Path(value)
