"""``dran import-weights``, ``dran export-weights`` and ``dran extract``.

import-weights builds a dran_lightning checkpoint from files a user has on disk (no download):
sources apply in the order --vgg, --retrieval, --dran (a later one overrides keys of an earlier one,
and every override is reported). Keys no source provides keep their initialisation only where that
is legitimate (head, decoder, heads and damping when no DRAN checkpoint is given; the GeM exponent
when only VGG16 weights are given); they are listed in the printed report. Anything else missing,
unknown or mis-shaped is an error naming the keys.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dran_lightning.io.checkpoint import (
    DEFAULT_CHECKPOINT,
    check_state_dict,
    load_checkpoint_file,
    load_dran,
    official_localization,
    save_dran,
)

# Keys that may legitimately keep their initialisation when no DRAN checkpoint is imported.
TRAINED_BY_DRAN = ("extractor.head.", "extractor.decoder.", "extractor.adaptation.",
                   "extractor.uncertainty.", "optimizer.")  # fmt: skip


def register(subparsers) -> None:
    imp = subparsers.add_parser("import-weights", help="convert DRAN / cirtorch / VGG16 weights")
    imp.add_argument("--dran", type=Path, help="official DRAN checkpoint_best.tar")
    imp.add_argument("--retrieval", type=Path, help="cirtorch VGG16-GeM checkpoint (.pth[.tar])")
    imp.add_argument("--vgg", type=Path, help="torchvision VGG16 ImageNet state dict")
    imp.add_argument(
        "--head-init",
        choices=("random", "conv5"),
        default="random",
        help="initialisation of the localization head when no --dran is given",
    )
    imp.add_argument("--width", type=float, default=1.0, help="channel multiplier")
    imp.add_argument("--output", type=Path, required=True, help="output .ckpt")
    imp.set_defaults(func=run_import)

    exp = subparsers.add_parser("export-weights", help="write weights in the official layout")
    exp.add_argument("--checkpoint", type=Path, required=True, help="dran_lightning checkpoint")
    exp.add_argument("--format", choices=("dran",), default="dran")
    exp.add_argument("--output", type=Path, required=True, help="output .tar")
    exp.set_defaults(func=run_export)

    ext = subparsers.add_parser("extract", help="write the network outputs of one image (.npz)")
    ext.add_argument("--image", type=Path, required=True)
    ext.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help=f"dran_lightning checkpoint (default: {DEFAULT_CHECKPOINT.name}, embedded)",
    )
    ext.add_argument(
        "--resize-max", type=int, default=None, help="shrink so that the longer side is <= N px"
    )
    ext.add_argument("--hypercolumn", choices=("full", "light"), default="full")
    ext.add_argument("--output", type=Path, required=True, help="output .npz")
    ext.set_defaults(func=run_extract)  # fmt: skip


def _merge(state: dict, sources: dict, imported, name: str, report: list[str]) -> None:
    for key, value in imported.state.items():
        if key in state:
            diff = (state[key].float() - value.float()).abs().max().item()
            report.append(f"{key}: {name} overrides {sources[key]} (max abs difference {diff:.3g})")
        state[key] = value
        sources[key] = name
    report.extend(imported.notes)


def run_import(args: argparse.Namespace) -> int:
    from dran_lightning.models import DRAN
    from dran_lightning.models import conversion as cv

    if not (args.dran or args.retrieval or args.vgg):
        raise ValueError("import-weights needs at least one of --dran, --retrieval, --vgg")
    given = (("--dran", args.dran), ("--retrieval", args.retrieval), ("--vgg", args.vgg))
    source = ", ".join(f"{flag} {path}" for flag, path in given if path)
    state, sources, report = {}, {}, []
    whitening, pad, num_iters, localization = None, 2, 15, None
    for name, path, convert in (
        ("--vgg", args.vgg, cv.from_torchvision_vgg16),
        ("--retrieval", args.retrieval, cv.from_cirtorch),
        ("--dran", args.dran, cv.from_official_dran),
    ):
        if path is None:
            continue
        checkpoint = load_checkpoint_file(path, allow_numpy=True)
        imported = convert(checkpoint, what=str(path))
        _merge(state, sources, imported, name, report)
        if name == "--dran" and (localization := official_localization(checkpoint, imported.pad)):
            report.append(f"{path}: localization settings of the reference: {localization}")
        whitening = imported.whitening or whitening
        pad, num_iters = imported.pad or pad, imported.num_iters or num_iters
    model = DRAN(width=args.width, head_init=args.head_init, num_iters=num_iters, pad=pad)
    if whitening is not None:
        model.extractor.embedding.set_whitening(*whitening)
        state.update(zip(cv.WHITEN_KEYS, whitening))
    allowed = [k for k in model.state_dict() if args.dran is None and k.startswith(TRAINED_BY_DRAN)]
    if args.dran is None and args.retrieval is None:
        allowed.append("extractor.embedding.pool.p")
    missing = check_state_dict(model, state, source, allowed)
    model.load_state_dict(state, strict=False)
    if args.head_init == "conv5" and any(k.startswith("extractor.head.") for k in missing):
        model.extractor.init_head_from_conv5()
        report.append("extractor.head.*: copied from extractor.encoder.4 (--head-init conv5)")
        missing = [k for k in missing if not k.startswith("extractor.head.")]
    save_dran(model, args.output, localization, source=source)
    print(f"wrote {args.output}: {len(state)} tensors imported ({source})")
    for line in report:
        print(f"  note: {line}")
    for key in missing:
        print(f"  left at initialisation: {key}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from dran_lightning.models.conversion import WHITEN_KEYS, to_official_dran

    model = load_dran(args.checkpoint)
    state = model.state_dict()
    checkpoint = to_official_dran(state, model.config)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, args.output)
    print(f"wrote {args.output}: {len(checkpoint['model'])} tensors in the DRAN layout")
    dropped = [k for k in WHITEN_KEYS if k in state]
    if dropped:
        print(f"  not part of the DRAN format, not written: {', '.join(dropped)}")
    return 0


def run_extract(args: argparse.Namespace) -> int:
    from dran_lightning.io.images import read_image, resize_image

    net = load_dran(args.checkpoint).extractor
    image = read_image(args.image)
    h, w = image.shape[:2]
    if args.resize_max is not None and args.resize_max < 16:
        raise ValueError(f"--resize-max must be >= 16 pixels, got {args.resize_max}")
    if args.resize_max is not None and max(h, w) > args.resize_max:
        scale = args.resize_max / max(h, w)
        image = resize_image(
            image, size=(round(w * scale), round(h * scale)), interpolation="linear"
        )
    tensor = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None].float()
    with torch.inference_mode():
        out = net(tensor, hypercolumn=args.hypercolumn)
    arrays = {
        "global_descriptor": out.global_descriptor[0],
        "hypercolumn": out.hypercolumn[0],
        **{f"features_{i}": f[0] for i, f in enumerate(out.features)},
        **{f"confidences_{i}": c[0] for i, c in enumerate(out.confidences)},
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.output, **{k: v.numpy().astype(np.float32) for k, v in arrays.items()})
    print(f"wrote {args.output}: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in arrays.items()))
    return 0
