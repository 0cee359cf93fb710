"""``dran localize``, ``dran evaluate`` and ``dran demo``.

- ``localize``: hloc / visuallocalization.net conventions. Image names of the COLMAP model and of
  the query list (``name MODEL W H params...``) are relative to ``--images``; ``--output`` gets one
  line ``name qw qx qy qz tx ty tz`` (world-to-camera, qw >= 0) per query that has a pose, and a
  summary by status is printed (failures are listed with their reason, nothing is dropped). Every
  input (options, query lists, pairs, prior poses, output paths) is checked before the network
  and the map database are loaded; the outputs are replaced only when the run ends
  (``io.result_files``); the exit status says whether every query could be attempted
  (``runs.EXIT_STATUSES``).
- ``evaluate``: recall at (meters, degrees) thresholds and median errors, overall and per
  condition (the directory part of a query name); a missing pose is a failure. With ``--log``
  (``dran localize``'s), also the recall over the queries it calls reliable, the share of the
  queries kept and the share of the correct ones kept.
- ``demo``: the main job: a procedural street with day and night queries, its map database, the
  R+P+A / R+A / R+P recall table, per-stage timings and pictures, with the embedded weights.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

import numpy as np

from .arguments import positive_int, torch_device

TIMING_STAGES = ("image", "network", "retrieval", "matching", "pnp", "refinement", "total")


def default_device() -> str:
    """``cuda`` when a CUDA device is usable, else ``cpu`` (as Lightning's ``auto``)."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _localizer_parser(name: str, func, description: str, epilog: str | None = None,
                      exclude: tuple[str, ...] = (), default_config=None):  # fmt: skip
    """The :class:`~dran_lightning.commands.options.OptionsParser` of sub-command ``name`` with
    the network, the device and every Localizer/Database option (but ``exclude``)."""
    from .options import OptionsParser

    options = OptionsParser(name, func, description, epilog, default_config)
    options.add_argument(
        "--checkpoint", type=Path | None, default=None,
        help="weights (default: the embedded model)",
    )  # fmt: skip
    options.add_argument(
        "--device", type=torch_device, default=None, help="cpu, cuda, cuda:1 (default: cuda if any)"
    )
    options.add_argument(
        "--batch-size", type=positive_int, default=1, help="queries per forward pass"
    )
    options.add_options(exclude)
    return options


LOCALIZE_HELP = "localize query images in a COLMAP map"
DEMO_HELP = "procedural street: map, localize, recall, pictures"


def register(subparsers) -> None:
    from .options import placeholder

    placeholder(subparsers, "localize", LOCALIZE_HELP)
    _register_evaluate(subparsers)
    placeholder(subparsers, "demo", DEMO_HELP)


def command_parser(name: str):
    """The parser of ``dran localize`` or ``dran demo`` (``commands.options.OptionsParser``)."""
    return {"localize": _localize_parser, "demo": _demo_parser}[name]()


def _localize_parser():
    from .runs import EXIT_HELP

    options = _localizer_parser("localize", run_localize, LOCALIZE_HELP, EXIT_HELP)
    options.add_argument("--sfm", type=Path | None, required=True, help="COLMAP model directory")
    options.add_argument("--images", type=Path | None, required=True, help="image root of the map")
    options.add_argument(
        "--query-images", type=Path | None, default=None,
        help="image root of the queries (--images)",
    )  # fmt: skip
    options.add_argument(
        "--queries", type=Path, nargs="+", required=True,
        help="query lists 'name MODEL W H params...' or 'name' (camera from EXIF; paths or globs)",
    )  # fmt: skip
    options.add_argument(
        "--allow-names-outside-root", action="store_true",
        help="accept query names that are absolute or climb above the query image root with ..",
    )  # fmt: skip
    options.add_argument(
        "--output", type=Path | None, required=True,
        help="POSES.txt to write (as POSES.txt.partial until the run ends)",
    )  # fmt: skip
    options.add_argument(
        "--log", type=Path | None, default=None,
        help="JSONL record per query, written as it finishes",
    )  # fmt: skip
    options.add_argument(
        "--resume", action="store_true", help="keep the outputs, skip the queries done"
    )
    options.add_argument(
        "--pairs", type=Path | None, default=None,
        help="hloc pairs 'query db' per line: re-rank these instead of our retrieval",
    )  # fmt: skip
    options.add_argument(
        "--export-pairs", type=Path | None, default=None,
        help="write our retrieval as hloc pairs",
    )  # fmt: skip
    options.add_argument(
        "--prior-poses", type=Path | None, default=None,
        help="'name qw qx qy qz tx ty tz' priors: their nearest keyframes replace the retrieval",
    )  # fmt: skip
    options.add_argument("--database", type=Path | None, default=None, help="map cache (.h5)")
    options.add_argument(
        "--rebuild-database", action="store_true", help="even if built with other weights"
    )
    options.add_argument(
        "--pictures", type=Path | None, default=None,
        help="a picture per query, and a 3D view of the run, into this folder",
    )  # fmt: skip
    return options


def _register_evaluate(subparsers) -> None:
    ev = subparsers.add_parser("evaluate", help="recall of estimated poses against GT")
    ev.add_argument("--gt", type=Path, required=True, help="name qw qx qy qz tx ty tz")
    ev.add_argument("--poses", type=Path, required=True, help="name qw qx qy qz tx ty tz")
    ev.add_argument(
        "--thresholds", nargs="+", default=["0.25,2", "0.5,5", "5,10"], help="METERS,DEGREES ..."
    )
    ev.add_argument(
        "--log", type=Path, default=None,
        help="dran localize's JSON-lines log: also the recall over its reliable queries",
    )  # fmt: skip
    ev.set_defaults(func=run_evaluate)


def _demo_parser():
    options = _localizer_parser("demo", run_demo, DEMO_HELP, exclude=("mode",))
    options.add_argument("--output", type=Path, default=Path("outputs/demo"), help="folder")
    options.add_argument("--quick", action="store_true", help="fewer, smaller images")
    options.add_argument("--seed", type=int, default=0, help="of the procedural street")
    options.add_argument(
        "--num-db", type=int | None, default=None, help="map images (40, 16 with --quick)"
    )
    options.add_argument(
        "--queries-per-condition", type=int | None, default=None, help="10 (4 with --quick)"
    )
    options.add_argument(
        "--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
        help="640 480 (320 240 with --quick)",
    )  # fmt: skip
    return options


def _resolve(args: argparse.Namespace) -> argparse.Namespace:
    """The parsed ``args`` with the device chosen (``cuda`` if any, else ``cpu``)."""
    args.device = args.device or default_device()
    return args


def _thresholds(values: list[str]) -> list[tuple[float, float]]:
    out = []
    for v in values:
        try:
            t, r = (float(x) for x in v.split(","))
        except ValueError:
            t = r = math.nan
        if not (0 < t < math.inf and 0 < r < math.inf):
            raise ValueError(
                f"--thresholds: {v!r} is not METERS,DEGREES with two finite positive numbers"
            )
        out.append((t, r))
    return out


def _make_localizer(args: argparse.Namespace, **changes):
    """The Localizer of resolved ``args`` (``changes``: LocalizerOptions fields, e.g. the mode)."""
    from dataclasses import replace

    from dran_lightning.io.checkpoint import load_dran, read_localization_settings
    from dran_lightning.localization import Localizer

    options = replace(args.options, **changes)
    settings = read_localization_settings(args.checkpoint)
    return Localizer(load_dran(args.checkpoint), options, args.device, settings)


def _database_options(args: argparse.Namespace) -> dict:
    """The DatabaseOptions fields of parsed ``args`` (for ``Localizer.load_map``)."""
    return dict(args.database_options)


def timing_table(results) -> str:
    """Median seconds per stage over the localized queries."""
    rows = [r.timings for r in results if r.status != "failed"]
    if not rows:
        return "no localized query"
    med = {s: float(np.median([t.get(s, 0.0) for t in rows])) for s in TIMING_STAGES}
    return "median s/query: " + "  ".join(f"{s} {med[s]:.3f}" for s in TIMING_STAGES)


def compute_summary(localizer, recommended=None) -> str:
    """The hardware and the compute paths it selected, for the run summary; with
    ``recommended``, the checkpoint's options that were used."""
    from dran_lightning import hardware
    from dran_lightning.localization.matching import describe_paths
    from dran_lightning.models.hypercolumn import hypercolumn_channels

    opts, device, db = localizer.options, localizer.device, localizer.database
    channels = hypercolumn_channels(opts.hypercolumn, localizer.model.extractor.width)
    if db is not None and db.basis is not None:  # a compact map is matched in its subspace
        channels = db.basis.shape[1] + int(opts.center_hypercolumns)
    paths = describe_paths(opts.match_screen, device, channels, opts.compute_dtype)
    recorded = ", ".join(f"{k} {v}" for k, v in (recommended or {}).items())
    return (
        f"{hardware.capability(device).describe()}; compute {opts.compute_dtype}; {paths}; "
        f"{localizer.allocator}" + (f"; {db.describe()}" if db is not None else "")
        + (f"; the checkpoint's options: {recorded}" if recorded else "")
    )  # fmt: skip


def _check_options(args: argparse.Namespace) -> None:
    """Build the map database options of parsed ``args`` (a ValueError naming the option and
    its value; the localizer options are checked by the parser), before anything is loaded."""
    from dran_lightning.localization.database import DatabaseOptions

    DatabaseOptions(**_database_options(args))


def _check_folder(flag: str, path: Path) -> None:
    if not path.is_dir():
        state = "is not a directory" if path.exists() else "does not exist"
        raise FileNotFoundError(f"{flag} {path} {state}")


def _listed(path: Path, names, entries) -> None:
    """Refuse a pairs or prior-pose file that names none of the listed queries."""
    listed = {e.name for e in entries}
    if not listed & set(names):
        example = next(iter(names), None)
        raise ValueError(
            f"{path} names none of the {len(listed)} listed queries (it names {len(names)}, "
            f"e.g. {example!r}; the lists name e.g. {entries[0].name!r})"
        )


def _candidates_and_priors(args: argparse.Namespace, entries) -> tuple[dict | None, dict | None]:
    """The ``--pairs`` candidates (every name checked against the model's images) and the
    ``--prior-poses``, each naming at least one listed query."""
    from dran_lightning.geometry import Pose
    from dran_lightning.io.colmap import read_model
    from dran_lightning.io.lists import read_pairs, read_poses

    candidates = priors = None
    if args.pairs is not None:
        candidates = read_pairs(args.pairs)
        _listed(args.pairs, candidates, entries)
        known = set(read_model(args.sfm).image_names)
        unknown = sorted({n for names in candidates.values() for n in names} - known)
        if unknown:
            raise ValueError(
                f"{args.pairs} names {len(unknown)} images that are not in the map {args.sfm}: "
                f"{', '.join(unknown[:5])}"
            )
    if args.prior_poses is not None:
        poses = read_poses(args.prior_poses)
        _listed(args.prior_poses, poses, entries)
        priors = {name: Pose.from_colmap(q, t) for name, (q, t) in poses.items()}
    return candidates, priors


def run_localize(args: argparse.Namespace) -> int:
    from dran_lightning.io.lists import read_query_lists
    from dran_lightning.io.result_files import ResultFiles

    from .runs import localize_into, report

    args = _resolve(args)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # every input first: a mistake costs no network load, no map database, no output
    _check_options(args)
    _check_folder("--images", args.images)
    query_images = args.query_images or args.images
    _check_folder("--query-images" if args.query_images else "--images", query_images)
    entries = read_query_lists(args.queries, query_images, args.allow_names_outside_root)
    candidates, priors = _candidates_and_priors(args, entries)
    files = ResultFiles(args.output, args.log, args.export_pairs, resume=args.resume)
    skipped = sum(e.name in files.done for e in entries)
    localizer = _make_localizer(args)
    localizer.load_map(
        args.sfm, args.images, args.database, rebuild=args.rebuild_database,
        **_database_options(args),
    )  # fmt: skip
    pictures = None
    if args.pictures is not None:
        from dran_lightning.viz.run import RunPictures

        pictures = RunPictures(args.pictures, localizer, query_images)
    with files:
        run = localize_into(
            localizer, entries, query_images, files, args.batch_size, candidates, priors,
            on_result=pictures,
        )  # fmt: skip
    report(run, len(entries), skipped, args.output)
    print(timing_table(run.results))
    print(compute_summary(localizer, args.recommended))
    written = sum(r.q_from_world is not None for r in run.results)
    print(
        f"wrote {written} poses to {args.output}" + (f", the log to {args.log}" if args.log else "")
    )
    if pictures is not None:
        pictures.finish(run.results, args.sfm)
        print(f"wrote {len(run.results)} query pictures and the 3D view to {args.pictures}")
    return run.exit_code


def run_evaluate(args: argparse.Namespace) -> int:
    from dran_lightning.io.lists import read_poses
    from dran_lightning.localization import evaluate_poses

    evaluation = evaluate_poses(
        read_poses(args.gt), read_poses(args.poses), _thresholds(args.thresholds)
    )
    print(evaluation.format(f"{args.poses} against {args.gt}"))
    if args.log is not None:
        from dran_lightning.localization.evaluation import evaluate_subset, format_subset

        subset = evaluate_subset(evaluation, _reliable_names(args.log))
        title = (
            f"\nreliable queries of {args.log}: kept, recall over them / share of the correct kept"
        )
        print(format_subset(subset, evaluation.thresholds, title))
    return 0


def _reliable_names(path: Path) -> set[str]:
    """The names of the records of a ``dran localize --log`` file whose ``reliable`` is true."""
    import json

    names = set()
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            name, reliable = record["name"], record["reliable"]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(
                f"{path}, line {number}: not a dran localize log record with 'name' and "
                f"'reliable' ({type(err).__name__}: {err})"
            ) from None
        if reliable:
            names.add(name)
    return names


def run_demo(args: argparse.Namespace) -> int:
    from dran_lightning.io.lists import read_poses, read_query_list, write_poses
    from dran_lightning.localization import evaluate_poses, summarize
    from dran_lightning.world import export_scene

    args = _resolve(args)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.output)
    size = tuple(args.image_size or ((320, 240) if args.quick else (640, 480)))
    num_db = args.num_db or (16 if args.quick else 40)
    per_condition = args.queries_per_condition or (4 if args.quick else 10)
    tic = time.perf_counter()
    bench = export_scene(
        out / "benchmark", seed=args.seed, num_db=num_db, queries_per_condition=per_condition,
        conditions=("day", "night"), image_size=size,
    )  # fmt: skip
    print(f"procedural street: {num_db} db + {2 * per_condition} query images at {size[0]}x"
          f"{size[1]} in {time.perf_counter() - tic:.1f} s -> {bench.root}")  # fmt: skip
    localizer = _make_localizer(args, mode="full")
    tic = time.perf_counter()
    try:  # the demo's own database, kept between runs
        localizer.load_map(bench.sfm, bench.images, out / "database.h5", **_database_options(args))
    except ValueError as err:  # made with other weights (an updated checkpoint) or kind: replaced
        print(f"{err}: the demo rebuilds its own database")
        localizer.load_map(
            bench.sfm, bench.images, out / "database.h5", rebuild=True, **_database_options(args)
        )
    print(f"map database: {len(localizer.database)} keyframes in {time.perf_counter() - tic:.1f} s")
    print(compute_summary(localizer, args.recommended))
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    runs = localizer.localize_modes(  # one network pass per query, one re-ranking for two modes
        entries, bench.images, ("full", "R+A", "R+P"), args.batch_size, progress=True,
        details=("full",),
    )  # fmt: skip
    for mode, title in (("full", "R+P+A"), ("R+A", "R+A"), ("R+P", "R+P")):
        results = runs[mode]
        estimates = {r.name: r.colmap_pose() for r in results if r.q_from_world is not None}
        write_poses(out / f"poses_{title}.txt", estimates)
        print()
        print(evaluate_poses(gt, estimates).format(f"== {title}: {summarize(results)}"))
        print(timing_table(results))
        if mode == "full":
            _demo_pictures(out / "pictures", localizer, results, bench, gt)
    return 0


def _demo_pictures(folder: Path, localizer, results, bench, gt) -> None:
    """Every query's picture, a quarter of them with features, and the 3D view (skipped, with
    a word, without matplotlib)."""
    try:
        from dran_lightning.viz.run import write_run_pictures

        some = {r.name for r in results[:: max(1, len(results) // 4)]}
        paths = write_run_pictures(folder, localizer, results, bench.images, bench.sfm, gt,
                                   features=some, progress=False)  # fmt: skip
    except ImportError as err:
        print(f"\npictures skipped: {err}")
        return
    print(f"\n{len(paths)} pictures in {folder} (queries/, features/, map_3d.png)")
