"""Write a training checkpoint as a compact DRAN checkpoint (e.g. the embedded default weights).

python -m dran_lightning.commands.export SOURCE.ckpt OUTPUT.ckpt [--half] [--description TEXT]
    [--stage STAGE1.ckpt --stage STAGE2.ckpt ...] [--localizer-options '{lm_damping: 0.0}']

``--stage`` names the Lightning training checkpoints of the runs that made SOURCE, in order; what
each says about its run (module and datamodule with their arguments, the steps trained, and for
a COLMAP-map datamodule the map's size) is recorded as the ``training`` metadata: the recipe
travels with the weights. An exported checkpoint given as a stage stands for the stages it
records (the weights a later stage started from). ``--localizer-options`` (a YAML mapping of
``LocalizerOptions`` fields) records the options the weights localize best with
(``io.checkpoint``'s ``localizer_options``; without it, those SOURCE records): the localizer
takes them in place of its defaults.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import torch

from ..io.checkpoint import load_dran, read_localizer_options, save_dran

_NOT_RECORDED = ("_instantiator",)


def stage_record(path: str | Path, checkpoint) -> dict:
    """What a Lightning training checkpoint says about its run (plain data), from the file's
    contents ``checkpoint`` (`stage_records` reads them).

    Returns:
        ``{"checkpoint", "steps", "model": {"_class_path", init args...}, "data": {...}}``;
        a datamodule with an ``sfm`` model that can still be read adds ``"map": {"images",
        "points3D"}``.
    Raises:
        ValueError: not a Lightning training checkpoint of a run.
    """
    path = Path(path)
    keys = ("global_step", "hyper_parameters", "datamodule_hyper_parameters")
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in keys):
        raise ValueError(
            f"{path} is not a Lightning training checkpoint of a run: it needs "
            f"{', '.join(keys)} (a checkpoint written by `dran fit`)"
        )

    def plain(hparams) -> dict:
        return {k: v for k, v in dict(hparams).items() if k not in _NOT_RECORDED}

    record = {
        "checkpoint": str(path),
        "steps": int(checkpoint["global_step"]),
        "model": plain(checkpoint["hyper_parameters"]),
        "data": plain(checkpoint["datamodule_hyper_parameters"]),
    }
    sfm, images = record["data"].get("sfm"), record["data"].get("images")
    if sfm is not None and Path(sfm).is_dir():
        from ..io.colmap import read_model

        model = read_model(sfm, images)
        record["map"] = {"images": model.num_images, "points3D": len(model.points3D)}
    return record


def stage_records(path: str | Path) -> list[dict]:
    """The records of the runs that made ``path``: a Lightning training checkpoint's own
    (`stage_record`), or the ``training`` records an exported checkpoint carries (the stages
    that made the weights a later stage started from).

    Raises:
        FileNotFoundError: no file. ValueError: neither, or an export that records no stages.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training checkpoint not found: {path}")
    saved = torch.load(path, map_location="cpu", weights_only=True)
    run = "datamodule_hyper_parameters"  # what an export does not keep
    if isinstance(saved, dict) and "dran_lightning" in saved and run not in saved:
        records = saved.get("hyper_parameters", {}).get("training")
        if not records:
            raise ValueError(f"{path} is an exported checkpoint that records no stages")
        return list(records)
    return [stage_record(path, saved)]


def export_checkpoint(
    source: str | Path,
    output: str | Path,
    half: bool = False,
    description: str = "",
    stages: list[str | Path] = (),
    localizer_options: dict | None = None,
) -> Path:
    """Read any DRAN checkpoint ``source`` (``load_dran``) and write it with ``save_dran``.

    Args:
        source: a Lightning training checkpoint of a DRAN module or a dran_lightning checkpoint.
        output: the file to write.
        half: store floating-point tensors as float16 (half the size); ``load_dran`` and
            ``load_from_checkpoint`` load them back into the float32 network.
        description: recorded as the checkpoint's ``source``.
        stages: the training checkpoints of the runs that made ``source``, in order, recorded
            as the ``training`` metadata (`stage_records`: an exported checkpoint gives the
            stages it records).
        localizer_options: ``LocalizerOptions`` fields recorded with the weights (checked);
            None: those ``source`` records.
    Raises:
        ValueError: ``localizer_options`` that ``LocalizerOptions`` refuses.
    """
    from ..localization.options import checked_options

    if localizer_options is None:
        localizer_options = read_localizer_options(source)
    checked_options(localizer_options, f"export to {output}")
    records = [record for stage in stages for record in stage_records(stage)]
    model = load_dran(source)
    if half:
        model = copy.deepcopy(model).half()
    meta = {"training": records} if records else {}
    return save_dran(
        model,
        output,
        localizer_options=localizer_options,
        source=description or f"exported from {Path(source).name}",
        **meta,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source")
    parser.add_argument("output")
    parser.add_argument("--half", action="store_true", help="store float16 tensors")
    parser.add_argument("--description", default="", help="recorded as the checkpoint's source")
    parser.add_argument(
        "--stage", action="append", default=[],
        help="a training checkpoint of the recipe, or an export standing for the stages it "
        "records (repeat, in order): recorded with the weights",
    )  # fmt: skip
    parser.add_argument(
        "--localizer-options", type=_yaml_mapping, default=None,
        help="a YAML mapping of LocalizerOptions fields recorded with the weights",
    )  # fmt: skip
    args = parser.parse_args(argv)
    export_checkpoint(
        args.source, args.output, args.half, args.description, args.stage, args.localizer_options
    )


def _yaml_mapping(text: str) -> dict:
    import yaml

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise argparse.ArgumentTypeError(f"not YAML: {error}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(
            f"expected a mapping such as '{{lm_iters: 50}}', got {text!r}"
        )
    return value


if __name__ == "__main__":
    main()
