"""Write a training checkpoint as a compact DRAN checkpoint (e.g. the embedded default weights).

python -m dran_lightning.commands.export SOURCE.ckpt OUTPUT.ckpt [--half] [--description TEXT]
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

from ..io.checkpoint import load_dran, save_dran


def export_checkpoint(
    source: str | Path, output: str | Path, half: bool = False, description: str = ""
) -> Path:
    """Read any DRAN checkpoint ``source`` (``load_dran``) and write it with ``save_dran``.

    Args:
        source: a Lightning training checkpoint of a DRAN module or a dran_lightning checkpoint.
        output: the file to write.
        half: store floating-point tensors as float16 (half the size); ``load_dran`` and
            ``load_from_checkpoint`` load them back into the float32 network.
        description: recorded as the checkpoint's ``source``.
    """
    model = load_dran(source)
    if half:
        model = copy.deepcopy(model).half()
    return save_dran(model, output, source=description or f"exported from {Path(source).name}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source")
    parser.add_argument("output")
    parser.add_argument("--half", action="store_true", help="store float16 tensors")
    parser.add_argument("--description", default="", help="recorded as the checkpoint's source")
    args = parser.parse_args(argv)
    export_checkpoint(args.source, args.output, args.half, args.description)


if __name__ == "__main__":
    main()
