"""The ``dran`` command.

``dran fit|validate|test|predict --config FILE`` go to LightningCLI
(``dran_lightning.commands.lightning``); every other sub-command is an argparse command registered
by a module of ``dran_lightning.commands`` (each exposes ``register(subparsers)`` and sets
``func`` on its parser).
"""

from __future__ import annotations

import argparse
import importlib
import sys

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")
COMMAND_MODULES = (
    "dran_lightning.commands.weights",
    "dran_lightning.commands.localize",
    "dran_lightning.commands.mapping",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dran",
        description="DRAN visual localization. Training: dran fit|validate|test|predict --config "
        "FILE (LightningCLI; see `dran fit --help`).",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_SUBCOMMANDS:
        from dran_lightning.commands.lightning import run_lightning_cli

        run_lightning_cli(argv)
        return 0
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
