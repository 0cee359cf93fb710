"""``dran localize``, ``dran evaluate`` and ``dran demo``.

- ``localize``: hloc / visuallocalization.net conventions. Image names of the COLMAP model and of
  the query list (``name MODEL W H params...``) are relative to ``--images``; ``--output`` gets one
  line ``name qw qx qy qz tx ty tz`` (world-to-camera, qw >= 0) per query that has a pose, and a
  summary by status is printed (failures are listed with their reason, nothing is dropped).
- ``evaluate``: recall at (meters, degrees) thresholds and median errors, overall and per
  condition (the directory part of a query name); a missing pose is a failure.
- ``demo``: the main job: a procedural street with day and night queries, its map database, the
  R+P+A / R+A / R+P recall table, per-stage timings and pictures, with the embedded weights.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
import time
from pathlib import Path

import numpy as np

STATUS_ORDER = ("refined", "pnp_only", "retrieval_only", "failed")
TIMING_STAGES = ("image", "network", "retrieval", "matching", "pnp", "refinement", "total")


def _localizer_arguments(
    p: argparse.ArgumentParser, lm_damping: float | None = None, lm_iters: int = 100
) -> None:
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the embedded weights")
    p.add_argument("--retrieval-top-k", type=int, default=5, help="keyframes retrieved (K)")
    p.add_argument("--num-candidates", type=int, default=5, help="keyframes re-ranked (N)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--resize-max", type=int, default=1024, help="longer image side (px)")
    p.add_argument("--batch-size", type=int, default=1, help="queries per forward pass")
    p.add_argument("--lm-iters", type=int, default=lm_iters, help="LM iterations per level")
    p.add_argument(
        "--lm-damping",
        type=float,
        default=lm_damping,
        help=f"fixed LM damping (default: {lm_damping or 'the learned one'})",
    )


def _guard(func):
    """Report bad input (missing files, malformed lists, wrong checkpoints) without a traceback."""

    @functools.wraps(func)
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except (FileNotFoundError, ValueError) as err:
            print(f"dran {args.command}: error: {err}", file=sys.stderr)
            return 2

    return run


def register(subparsers) -> None:
    loc = subparsers.add_parser("localize", help="localize query images in a COLMAP map")
    loc.add_argument("--sfm", type=Path, required=True, help="COLMAP model directory")
    loc.add_argument("--images", type=Path, required=True, help="image root of model and queries")
    loc.add_argument("--queries", type=Path, required=True, help="name MODEL W H params... list")
    loc.add_argument("--output", type=Path, required=True, help="POSES.txt to write")
    loc.add_argument("--database", type=Path, default=None, help="map cache (.h5)")
    loc.add_argument("--rebuild-database", action="store_true", help="even if built elsewise")
    loc.add_argument("--mode", choices=("full", "R+A", "R+P", "light"), default="full")
    _localizer_arguments(loc)
    loc.set_defaults(func=_guard(run_localize))

    ev = subparsers.add_parser("evaluate", help="recall of estimated poses against GT")
    ev.add_argument("--gt", type=Path, required=True, help="name qw qx qy qz tx ty tz")
    ev.add_argument("--poses", type=Path, required=True, help="name qw qx qy qz tx ty tz")
    ev.add_argument(
        "--thresholds", nargs="+", default=["0.25,2", "0.5,5", "5,10"], help="METERS,DEGREES ..."
    )
    ev.set_defaults(func=_guard(run_evaluate))

    demo = subparsers.add_parser("demo", help="procedural street: map, localize, recall, pictures")
    demo.add_argument("--output", type=Path, default=Path("outputs/demo"))
    demo.add_argument("--quick", action="store_true", help="fewer, smaller images")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--num-db", type=int, default=None, help="default 40 (16 with --quick)")
    demo.add_argument("--queries-per-condition", type=int, default=None, help="10 (4 quick)")
    demo.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"))
    # The embedded model's learned damping (trained with 5 LM iterations) stalls localization's
    # 100: the demo uses a fixed one unless told otherwise.
    _localizer_arguments(demo, lm_damping=1e-2, lm_iters=30)
    demo.set_defaults(func=_guard(run_demo))


def _thresholds(values: list[str]) -> list[tuple[float, float]]:
    out = []
    for v in values:
        try:
            t, r = (float(x) for x in v.split(","))
        except ValueError:
            raise SystemExit(f"dran evaluate: threshold {v!r} is not METERS,DEGREES") from None
        out.append((t, r))
    return out


def _make_localizer(args, **options):
    from dran_lightning.localization import Localizer

    return Localizer.from_checkpoint(
        args.checkpoint,
        device=args.device,
        retrieval_top_k=args.retrieval_top_k,
        num_candidates=args.num_candidates,
        compute_dtype=args.compute_dtype,
        lm_iters=args.lm_iters,
        lm_damping=args.lm_damping,
        **options,
    )


def write_results(path: Path, results) -> int:
    """Write the poses of ``results`` (skipping those without one); returns how many."""
    from dran_lightning.io.lists import write_poses

    poses = {}
    for r in results:
        if r.q_from_world is not None:
            q, t = r.q_from_world.to_colmap()
            poses[r.name] = (q.numpy(), t.numpy())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_poses(path, poses)
    return len(poses)


def summarize(results) -> str:
    """``localized k / n (refined a, pnp_only b, ...)`` plus one line per failure."""
    counts = {s: sum(r.status == s for r in results) for s in STATUS_ORDER}
    located = len(results) - counts["failed"]
    lines = [
        f"localized {located} / {len(results)} queries ("
        + ", ".join(f"{s} {counts[s]}" for s in STATUS_ORDER)
        + ")"
    ]
    lines += [f"  failed {r.name}: {r.message}" for r in results if r.status == "failed"]
    return "\n".join(lines)


def timing_table(results) -> str:
    """Median seconds per stage over the localized queries."""
    rows = [r.timings for r in results if r.status != "failed"]
    if not rows:
        return "no localized query"
    med = {s: float(np.median([t.get(s, 0.0) for t in rows])) for s in TIMING_STAGES}
    return "median s/query: " + "  ".join(f"{s} {med[s]:.3f}" for s in TIMING_STAGES)


def compute_summary(localizer) -> str:
    """The hardware and the compute paths it selected, for the run summary."""
    from dran_lightning import hardware
    from dran_lightning.localization.matching import describe_paths
    from dran_lightning.models.hypercolumn import hypercolumn_channels

    opts, device = localizer.options, localizer.device
    channels = hypercolumn_channels(opts.hypercolumn, localizer.model.extractor.width)
    paths = describe_paths(opts.match_screen, device, channels, opts.compute_dtype)
    return f"{hardware.capability(device).describe()}; compute {opts.compute_dtype}; {paths}"


def run_localize(args: argparse.Namespace) -> int:
    from dran_lightning.io.lists import read_query_list

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    entries = read_query_list(args.queries)
    localizer = _make_localizer(args, mode=args.mode)
    localizer.load_map(
        args.sfm, args.images, args.database, rebuild=args.rebuild_database,
        resize_max=args.resize_max,
    )  # fmt: skip
    results = localizer.localize_list(entries, args.images, args.batch_size, progress=True)
    written = write_results(args.output, results)
    print(summarize(results))
    print(timing_table(results))
    print(compute_summary(localizer))
    print(f"wrote {written} poses to {args.output}")
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    from dran_lightning.io.lists import read_poses
    from dran_lightning.localization import evaluate_poses

    evaluation = evaluate_poses(
        read_poses(args.gt), read_poses(args.poses), _thresholds(args.thresholds)
    )
    print(evaluation.format(f"{args.poses} against {args.gt}"))
    return 0


def run_demo(args: argparse.Namespace) -> int:
    from dran_lightning.datamodules.synthetic import export_benchmark
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import evaluate_poses

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.output)
    size = tuple(args.image_size or ((320, 240) if args.quick else (640, 480)))
    num_db = args.num_db or (16 if args.quick else 40)
    per_condition = args.queries_per_condition or (4 if args.quick else 10)
    tic = time.perf_counter()
    bench = export_benchmark(
        out / "benchmark", seed=args.seed, num_db=num_db, queries_per_condition=per_condition,
        conditions=("day", "night"), image_size=size,
    )  # fmt: skip
    print(f"procedural street: {num_db} db + {2 * per_condition} query images at {size[0]}x"
          f"{size[1]} in {time.perf_counter() - tic:.1f} s -> {bench.root}")  # fmt: skip
    localizer = _make_localizer(args, mode="full")
    tic = time.perf_counter()
    localizer.load_map(bench.sfm, bench.images, out / "database.h5", resize_max=args.resize_max)
    print(f"map database: {len(localizer.database)} keyframes in {time.perf_counter() - tic:.1f} s")
    print(compute_summary(localizer))
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    for mode, title in (("full", "R+P+A"), ("R+A", "R+A"), ("R+P", "R+P")):
        results = localizer.with_options(mode=mode).localize_list(
            entries, bench.images, args.batch_size, return_details=mode == "full"
        )
        write_results(out / f"poses_{title}.txt", results)
        estimates = {
            r.name: r.q_from_world.to_colmap() for r in results if r.q_from_world is not None
        }
        estimates = {k: (q.numpy(), t.numpy()) for k, (q, t) in estimates.items()}
        print()
        print(evaluate_poses(gt, estimates).format(f"== {title}: {summarize(results)}"))
        print(timing_table(results))
        if mode == "full":
            paths = write_pictures(
                out / "pictures", localizer, results[:: max(1, len(results) // 4)]
            )
    print(f"\npictures: {', '.join(p.name for p in paths)} in {out / 'pictures'}")
    return 0


def write_pictures(folder: Path, localizer, results) -> list[Path]:
    """Per query (with details): matches to the winning keyframe (PnP inliers green), feature
    PCA per level (query | keyframe) and confidence per level (image | levels 0, 1, 2), PNG."""
    import cv2
    import torch

    from dran_lightning.callbacks.drawing import (
        confidence_to_heatmap,
        draw_matches,
        features_to_rgb,
        hstack_images,
    )
    from dran_lightning.geometry import Camera
    from dran_lightning.io.images import read_image, write_image
    from dran_lightning.localization.features import prepare_image

    def fit(picture: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        return cv2.resize(picture, size, interpolation=cv2.INTER_NEAREST)

    db, written = localizer.database, []
    for r in results:
        d = r.details
        if d is None:
            continue
        size = (d.image.shape[-1], d.image.shape[-2])
        ref_image, ref_cam = prepare_image(
            read_image(localizer.images_root / db.names[d.keyframe]),
            Camera(db.cameras.data[d.keyframe]),
            db.options.resize_max,
        )
        p2d_ref, _ = ref_cam.project(db.poses[d.keyframe].transform(torch.from_numpy(d.p3d)))
        with torch.no_grad():
            ref = localizer.model.extractor(
                ref_image[None].to(localizer.device), outputs=("features",)
            )
        pictures = {"matches": draw_matches(d.image, ref_image, d.p2d, p2d_ref, d.inliers)}
        for level in range(3):
            pair = features_to_rgb([d.features[level], ref.features[level][0]])
            pictures[f"features_l{level}"] = hstack_images([fit(p, size) for p in pair])
        heat = [fit(confidence_to_heatmap(c), size) for c in d.confidences]
        pictures["confidence"] = hstack_images(
            [fit(pictures["matches"][:, : size[0]], size), *heat]
        )
        stem = r.name.replace("/", "_").rsplit(".", 1)[0]
        for kind, picture in pictures.items():
            path = folder / f"{stem}_{kind}.png"
            write_image(path, picture)
            written.append(path)
    return written
