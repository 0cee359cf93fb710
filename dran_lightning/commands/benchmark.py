"""``dran benchmark aachen|cmu|robotcar``: the paper's benchmarks in their published layouts.

The dataset is read as published (``io.dataset_layouts``); every part (Aachen: one; CMU: a slice;
RobotCar: a condition, retrieval per camera) runs through ``localize_into`` with the settings of
``configs/benchmarks/<benchmark>.yaml`` (``--config`` another file; the flags after a config file
override it, ``commands.options``). The output folder holds::

    parts/<part>.txt, parts/<part>.jsonl    poses (query names) and the per-query log, written
                                            as the queries finish
    queries/<part>_queries_with_intrinsics.txt   the queries as run, with their cameras
    settings.json                           the options of the results in the folder
    dran_<benchmark>_submission.txt         every pose of the folder in the file
                                            visuallocalization.net takes

A rerun with the same output folder resumes: finished parts are skipped without loading their
map, finished queries without localizing them; a folder of other settings is refused. SIGINT /
SIGTERM end the run with its work and the submission written (exit ``128 + signal``); else the
exit status says whether every query could be attempted (``runs.EXIT_STATUSES``). Where ground
truth exists (CMU's training slices, ``--gt``) the recall table is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import re
import signal
import sys
from pathlib import Path

from .localize import _database_options, _localizer_parser, _make_localizer, _resolve, timing_table
from .runs import (
    EXIT_HELP,
    Interrupted,
    Run,
    defer_signals,
    localize_into,
    report,
    stop_on_signals,
)

SUBMISSION = "dran_{benchmark}_submission.txt"


def slice_range(text: str) -> str:
    """A CMU slice number or an inclusive range ``2-6`` (checked; kept as text)."""
    slice_numbers(text)
    return str(text).strip()


def slice_numbers(text: str) -> tuple[int, ...]:
    """The slices of a CMU slice number or inclusive range ``2-6``."""
    match = re.fullmatch(r"(\d+)(?:-(\d+))?", str(text).strip())
    if match is None:
        raise argparse.ArgumentTypeError(f"expected a slice number or a range N-M, got {text!r}")
    first, last = int(match[1]), int(match[2] or match[1])
    if last < first:
        raise argparse.ArgumentTypeError(f"empty slice range {text!r}")
    return tuple(range(first, last + 1))


def default_config(benchmark: str) -> Path:
    """The shipped settings of ``benchmark`` (``configs/benchmarks/<benchmark>.yaml``)."""
    import dran_lightning.configs

    return Path(dran_lightning.configs.__file__).parent / "benchmarks" / f"{benchmark}.yaml"


HELP = "Aachen Day-Night, Extended CMU Seasons, RobotCar Seasons as published"


def register(subparsers) -> None:
    from .options import placeholder

    placeholder(subparsers, "benchmark", HELP)


def command_parser(name: str = "benchmark"):
    """The parser of ``dran benchmark`` (``commands.options.OptionsParser``)."""
    from dran_lightning.io.dataset_layouts import BENCHMARKS, ROBOTCAR_CONDITIONS

    options = _localizer_parser(
        name, run_benchmark, HELP, EXIT_HELP,
        default_config=lambda given: default_config(given["benchmark"]),
    )  # fmt: skip
    options.parser.add_argument("benchmark", choices=BENCHMARKS, help="the dataset")
    options.add_argument("--root", type=Path | None, required=True, help="the dataset folder")
    options.add_argument("--output", type=Path | None, required=True, help="RESULTS_DIR (resumed)")
    options.add_argument(
        "--maps", type=Path | None, default=None,
        help="folder of the sfm_superpoint+superglue models (hloc's outputs; default: --root)",
    )  # fmt: skip
    options.add_argument(
        "--slices", type=slice_range, nargs="+", default=None,
        help="CMU slices, e.g. 2 3 7-9 (default: the test slices present)",
    )  # fmt: skip
    options.add_argument(
        "--conditions", nargs="+", default=None, choices=ROBOTCAR_CONDITIONS, metavar="CONDITION",
        help=f"RobotCar conditions, of {', '.join(ROBOTCAR_CONDITIONS)} (default: those present)",
    )  # fmt: skip
    options.add_argument(
        "--gt", type=Path | None, default=None,
        help="ground-truth poses 'name qw qx qy qz tx ty tz' (query or submission names)",
    )  # fmt: skip
    options.add_argument(
        "--database-dir", type=Path | None, default=None,
        help="folder of the map databases (default: the cache, see dran localize)",
    )  # fmt: skip
    options.add_argument(
        "--rebuild-database", action="store_true", help="even if built with other weights"
    )
    return options


def _settings(args: argparse.Namespace, localizer) -> dict:
    """What the results of an output folder depend on (``settings.json``)."""
    return {
        "benchmark": args.benchmark,
        "checkpoint": None if args.checkpoint is None else str(Path(args.checkpoint).resolve()),
        "localizer": dataclasses.asdict(localizer.options),
        "database": _database_options(args),
    }


def _flatten(settings: dict) -> dict:
    """``{"group.field": value}`` of nested settings, as JSON gives them back."""
    flat = {}
    for key, value in json.loads(json.dumps(settings)).items():
        if isinstance(value, dict):
            flat.update({f"{key}.{name}": v for name, v in value.items()})
        else:
            flat[key] = value
    return flat


def _check_settings(path: Path, settings: dict) -> None:
    """Write ``settings`` to ``path``, or refuse when it holds other ones."""
    if path.is_file():
        try:
            before = _flatten(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, AttributeError) as err:
            raise ValueError(f"{path} is not a settings file ({err}): remove it") from None
        now = _flatten(settings)
        changed = [k for k in sorted(set(before) | set(now)) if before.get(k) != now.get(k)]
        if changed:
            shown = "; ".join(f"{k}: {before.get(k)!r} there, {now.get(k)!r} now" for k in changed)
            raise ValueError(
                f"{path.parent} holds results of other settings ({shown}): give another "
                f"--output, or remove {path} to mix them"
            )
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=2) + "\n", encoding="utf-8")


def _part_order(name: str) -> tuple:
    """Natural order of part names (``slice2`` before ``slice10``)."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def write_submission(out: Path, benchmark: str) -> tuple[Path, int]:
    """Every pose of ``out/parts/*.txt`` (parts in natural order, queries in file order) under
    its submission name into ``out/dran_<benchmark>_submission.txt``; returns the path and the
    number of poses.

    Raises:
        ValueError: two queries with the same submission name.
    """
    from dran_lightning.io.dataset_layouts import submission_name
    from dran_lightning.io.lists import read_poses, write_poses

    poses, source = {}, {}
    for path in sorted((out / "parts").glob("*.txt"), key=lambda p: _part_order(p.stem)):
        for name, pose in read_poses(path).items():
            key = submission_name(benchmark, name)
            if key in poses:
                raise ValueError(f"{name} of {path} and a query of {source[key]} are both "
                                 f"{key!r} in the submission")  # fmt: skip
            poses[key], source[key] = pose, path
    path = out / SUBMISSION.format(benchmark=benchmark)
    write_poses(path, poses)
    return path, len(poses)


def run_benchmark(args: argparse.Namespace) -> int:
    from dran_lightning.io.dataset_layouts import benchmark_parts
    from dran_lightning.io.lists import read_poses, write_query_list

    config = args.settings
    args = _resolve(args)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for name, value, benchmark in (("--slices", args.slices, "cmu"),
                                   ("--conditions", args.conditions, "robotcar")):  # fmt: skip
        if value is not None and args.benchmark != benchmark:
            raise ValueError(f"{name} is an option of dran benchmark {benchmark}, not of "
                             f"{args.benchmark}")  # fmt: skip
    slices = (
        None if args.slices is None else sorted({n for r in args.slices for n in slice_numbers(r)})
    )
    parts = benchmark_parts(args.benchmark, args.root, args.maps, slices, args.conditions)
    user_gt = read_poses(args.gt) if args.gt is not None else None
    out = Path(args.output)
    localizer = _make_localizer(args)
    _check_settings(out / "settings.json", _settings(args, localizer))
    print(f"{args.benchmark}: {len(parts)} part(s), {sum(len(p.entries) for p in parts)} queries "
          f"(settings: {config})")  # fmt: skip
    (out / "queries").mkdir(exist_ok=True)
    results, interrupted = [], None
    with defer_signals() as received:  # the submission is written whatever happens
        try:
            with stop_on_signals():
                for part in parts:
                    write_query_list(out / "queries" / f"{part.name}_queries_with_intrinsics.txt",
                                     part.entries)  # fmt: skip
                    interrupted = _run_part(args, localizer, part, out, results)
                    if interrupted is not None:
                        break
        except Interrupted as stop:  # between queries (a map loading...)
            interrupted = stop.signum
            print(f"interrupted by {signal.Signals(stop.signum).name}; rerun the same command to "
                  "finish", file=sys.stderr)  # fmt: skip
        submission, count = write_submission(out, args.benchmark)
        print(timing_table(results))
        print(f"wrote {count} poses to {submission}; per-query logs in {out / 'parts'}")
        _print_recall(parts, out, user_gt)
    interrupted = interrupted or (received[0] if received else None)
    return Run(results, len(results), interrupted).exit_code


def _run_part(args: argparse.Namespace, localizer, part, out: Path, results: list) -> int | None:
    """Localize the queries of ``part`` not done yet into its files (results appended to
    ``results``); the signal that stopped it, or None."""
    from dran_lightning.io.result_files import ResultFiles

    entries = part.entries
    poses = out / "parts" / f"{part.name}.txt"
    with ResultFiles(poses, poses.with_suffix(".jsonl"), resume=True) as files:
        skipped = sum(e.name in files.done for e in entries)
        if skipped == len(entries):
            print(f"{part.name}: all {len(entries)} queries done")
            return None
        print(f"{part.name}: {len(entries) - skipped} of {len(entries)} queries to localize in "
              f"{part.sfm}")  # fmt: skip
        inferred = [e.intrinsics for e in entries if e.intrinsics != "list"]
        if inferred:
            print(f"{part.name}: {len(inferred)} queries have no intrinsics in the benchmark's "
                  f"files: camera from EXIF for {inferred.count('exif')}, the default field of "
                  f"view for {inferred.count('default')}")  # fmt: skip
        database = None
        if args.database_dir is not None:
            database = Path(args.database_dir) / f"{args.benchmark}-{part.name}.h5"
        localizer.load_map(part.sfm, part.map_images, database, rebuild=args.rebuild_database,
                           **_database_options(args))  # fmt: skip
        run = Run([], len(entries) - skipped)
        for group in part.groups:
            loc = localizer
            if group.retrieval_filter is not None:
                loc = localizer.with_options(retrieval_filter=group.retrieval_filter)
            done = localize_into(loc, group.entries, part.query_images, files, args.batch_size)
            run.results += done.results
            run.interrupted = done.interrupted
            if done.interrupted is not None:
                break
    report(run, len(entries), skipped, poses, hint="rerun the same command to finish")
    results += run.results
    return run.interrupted


def _print_recall(parts, out: Path, user_gt) -> None:
    """The recall table of the parts' poses against the ground truth of the layout (CMU's
    training slices) and ``user_gt`` (names as queries or as in the submission), where any."""
    from dran_lightning.io.dataset_layouts import submission_name
    from dran_lightning.io.lists import read_poses
    from dran_lightning.localization import evaluate_poses

    given = {}
    if user_gt is not None:
        benchmark = parts[0].benchmark
        given = {submission_name(benchmark, name): pose for name, pose in user_gt.items()}
    gt, estimates, used = {}, {}, set()
    for part in parts:
        path = out / "parts" / f"{part.name}.txt"
        poses = read_poses(path) if path.is_file() else {}
        for entry in part.entries:
            # one key per query, unique across parts, its condition the reported group
            key = f"{part.condition_of(entry.name)}/{part.name}:{entry.name.replace('/', ':')}"
            pose = given.get(submission_name(part.benchmark, entry.name))
            if pose is not None:
                used.add(submission_name(part.benchmark, entry.name))
            elif part.ground_truth is not None:
                pose = part.ground_truth.get(entry.name)
            if pose is not None:
                gt[key] = pose
                if entry.name in poses:
                    estimates[key] = poses[entry.name]
    if len(used) < len(given):
        extra = next(n for n in given if n not in used)
        print(f"{len(given) - len(used)} poses of the ground truth name no query of these parts "
              f"(e.g. {extra!r}): not evaluated")  # fmt: skip
    if gt:
        title = f"recall of {len(estimates)} poses against the ground truth of {len(gt)} queries"
        print(evaluate_poses(gt, estimates).format(title))
