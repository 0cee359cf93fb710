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

from pathlib import Path

from pytorch_lightning import LightningDataModule, LightningModule
from pytorch_lightning.cli import LightningCLI

CLI_KWARGS = {
    "subclass_mode_model": True,
    "subclass_mode_data": True,
    "save_config_kwargs": {"overwrite": True},
}


def run_lightning_cli(args: list[str], run: bool = True) -> LightningCLI:
    """Build (and with ``run`` execute) the LightningCLI.

    Args:
        args: command-line arguments, e.g. ``["fit", "--config", "configs/x.yaml"]``; with
            ``run=False`` leave out the sub-command (``["--config", "configs/x.yaml"]``): the
            model, datamodule and trainer are instantiated and returned without running.
    Returns:
        the LightningCLI (``.model``, ``.datamodule``, ``.trainer``).

    Raises:
        ValueError: a ``--config`` file that is not YAML text (naming the file, which
            jsonargparse's own message does not).
    """
    check_config_files(args)
    return LightningCLI(
        LightningModule, LightningDataModule, args=list(args), run=run, **CLI_KWARGS
    )


def check_config_files(args: list[str]) -> None:
    """Parse every ``--config FILE`` / ``-c FILE`` of ``args`` as YAML; absent files and inline
    YAML strings are left to jsonargparse (it names the former)."""
    import yaml

    for i, arg in enumerate(args):
        if arg in ("--config", "-c") and i + 1 < len(args):
            value = args[i + 1]
        elif arg.startswith("--config="):
            value = arg.split("=", 1)[1]
        else:
            continue
        path = Path(value)
        if not path.is_file():
            continue
        try:
            with open(path, encoding="utf-8") as stream:
                yaml.safe_load(stream)
        except UnicodeDecodeError as err:
            raise ValueError(f"{path}: not a UTF-8 text file ({err.reason})") from None
        except yaml.YAMLError as err:
            raise ValueError(f"{path}: not valid YAML: {err}") from None
