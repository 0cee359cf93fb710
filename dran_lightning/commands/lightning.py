"""LightningCLI wiring for ``dran fit|validate|test|predict --config FILE``.

Model and data are chosen in the config by ``class_path``/``init_args`` (subclass mode on the
LightningModule / LightningDataModule bases), so the training modules of ``dran_lightning.lit``,
the prediction module and any datamodule are all selectable without registering them here::

    model:
      class_path: dran_lightning.lit.DRANLocalizationModule
      init_args: {width: 0.25, num_iters: 5}
    data:
      class_path: dran_lightning.datamodules.SyntheticPairsDataModule
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from unittest import mock

from pytorch_lightning import LightningDataModule, LightningModule
from pytorch_lightning.cli import LightningCLI

CLI_KWARGS = {
    "subclass_mode_model": True,
    "subclass_mode_data": True,
    "save_config_kwargs": {"overwrite": True},
}


def packaged_config(name: str) -> Path | None:
    """The shipped config ``name`` (``x.yaml``, ``x`` or ``configs/x.yaml``) of the package
    ``dran_lightning.configs`` (the repository's configs/ folder), or None."""
    import dran_lightning.configs

    folder = Path(dran_lightning.configs.__file__).parent
    stem = Path(name).name
    for candidate in (stem, f"{stem}.yaml"):
        if (folder / candidate).is_file():
            return folder / candidate
    return None


def resolve_config_paths(args: list[str]) -> list[str]:
    """``--config NAME`` of a file that does not exist but is shipped -> the shipped file, so
    that ``dran fit --config synthetic_localization.yaml`` works from any directory."""
    out = list(args)
    for i, arg in enumerate(out):
        value = None
        if arg in ("--config", "-c") and i + 1 < len(out):
            value, slot = out[i + 1], i + 1
        elif arg.startswith("--config="):
            value, slot = arg.split("=", 1)[1], i
        if value is None or Path(value).exists():
            continue
        shipped = packaged_config(value)
        if shipped is not None:
            out[slot] = str(shipped) if slot != i else f"--config={shipped}"
    return out


def run_lightning_cli(args: list[str], run: bool = True) -> LightningCLI:
    """Build (and with ``run`` execute) the LightningCLI.

    Args:
        args: command-line arguments, e.g. ``["fit", "--config", "configs/x.yaml"]``; with
            ``run=False`` leave out the sub-command (``["--config", "configs/x.yaml"]``): the
            model, datamodule and trainer are instantiated and returned without running. A
            ``--config`` naming a shipped config that is not a file here uses the shipped one.
    Returns:
        the LightningCLI (``.model``, ``.datamodule``, ``.trainer``).
    """
    # LightningCLI warns when given args while sys.argv has arguments (ours are the args), and
    # Lightning itself calls jsonargparse functions that jsonargparse has deprecated (warnings
    # that name Lightning's lines, not ours)
    with mock.patch.object(sys, "argv", sys.argv[:1]), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module="pytorch_lightning")
        return LightningCLI(
            LightningModule,
            LightningDataModule,
            args=resolve_config_paths(args),
            run=run,
            **CLI_KWARGS,
        )
