"""The compact map database against the exact float32 cache, on the same queries in one run.

Two parts:

- bytes at full width: a randomly initialised ``DRANNet(width=1.0)`` (2048-channel full
  hypercolumn) maps a procedural street of ``--full-keyframes`` keyframes at 320x240 (up to 1,500
  corners per image); the compact file's size, everything included, divided by its point
  observations (target: at most 1024 bytes);
- accuracy: the embedded model (width 0.25) localizes ``dran demo``'s street (40 keyframes, 10
  day and 10 night queries at 640x480, seed 0) and the real sets of ``bench_real.py`` (its
  staging: ../shared/data, every 4th image a query, the map triangulated from the others' poses)
  with each storage: recall at the thresholds, medians, seconds per query, bytes per
  observation, and compact against exact (targets: recall within 1 point at every threshold,
  medians within 10 %, no query ``refined`` with the compact database whose pose is wrong, i.e.
  outside the loosest threshold, where the exact cache's is right).

Usage::

    python benchmarks/bench_compact.py [--sets temple fountain ...] [--max-size 640]
        [--full-keyframes 100] [--skip-full-width] [--work DIR]
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))
sys.path.insert(0, str(ROOT))

STORAGES = ("exact", "compact")


def observations(path: Path) -> int:
    """The point observations (records' points) of a database file."""
    with h5py.File(path, "r") as f:
        return sum(group["point_index"].shape[0] for group in f["keyframes"].values())


def bytes_per_observation(path: Path) -> float:
    return path.stat().st_size / max(1, observations(path))


def full_width_bytes(work: Path, keyframes: int) -> str:
    """The compact database of a random full-width network on a procedural street."""
    from dran_lightning.localization import DatabaseOptions, MapDatabase
    from dran_lightning.models import DRANNet
    from dran_lightning.world import export_scene
    from dran_lightning.world.sfm import MapOptions

    bench = export_scene(
        work / "full_width", num_db=keyframes, queries_per_condition=0, conditions=("day",),
        image_size=(320, 240), map_options=MapOptions(max_corners=1500),
    )  # fmt: skip
    torch.manual_seed(0)
    net = DRANNet(width=1.0)
    path = work / "full_width.h5"
    tic = time.perf_counter()
    db = MapDatabase.build(path, bench.sfm, bench.images, net, DatabaseOptions(), progress=False)
    seconds = time.perf_counter() - tic
    channels, dims = db.basis.shape
    db.close()
    count = observations(path)
    return (
        f"full width (DRANNet(width=1.0), random weights, {channels}-channel hypercolumn, "
        f"{dims} directions kept): {keyframes} keyframes, {count} observations "
        f"({count / keyframes:.0f} per keyframe), {path.stat().st_size / 1e6:.1f} MB = "
        f"{path.stat().st_size / count:.0f} bytes per observation (target <= 1024); "
        f"built in {seconds:.0f} s"
    )


def localize(sfm, images, query_root, entries, database: Path, storage: str) -> dict:
    """The queries localized with the embedded model on a database of ``storage``."""
    from dran_lightning.localization import Localizer

    loc = Localizer.from_checkpoint(None, storage=storage)
    tic = time.perf_counter()
    loc.load_map(sfm, images, database, progress=False)
    build = time.perf_counter() - tic
    tic = time.perf_counter()
    results = loc.localize_list(entries, query_root)
    seconds = (time.perf_counter() - tic) / len(entries)
    summary = loc.database.describe()
    loc.database.close()
    return {
        "results": {r.name: r for r in results},
        "poses": {r.name: r.colmap_pose() for r in results if r.q_from_world is not None},
        "seconds": seconds,
        "build": build,
        "bytes": bytes_per_observation(database),
        "describe": summary,
    }


def compare(title: str, gt: dict, thresholds, runs: dict) -> tuple[str, bool]:
    """Both tables, the ratios and whether the targets hold."""
    from dran_lightning.localization import evaluate_poses

    evaluations = {s: evaluate_poses(gt, runs[s]["poses"], thresholds) for s in STORAGES}
    heads = "".join(f" {f'{t:.3g}m,{r:.3g}deg':>14}" for t, r in evaluations["exact"].thresholds)
    lines = [
        f"== {title}: {len(gt)} queries",
        f"{'storage':<9}{heads} {'med t':>9} {'med R':>8} {'s/query':>8} {'B/obs':>7}",
    ]
    for storage in STORAGES:
        stats, run = evaluations[storage].stats["all"], runs[storage]
        recall = "".join(f" {100 * r:>13.1f}%" for r in stats.recall)
        lines.append(
            f"{storage:<9}{recall} {stats.median_t:>9.4f} {stats.median_R:>8.3f} "
            f"{run['seconds']:>8.2f} {run['bytes']:>7.0f}"
        )
    exact, compact = (evaluations[s].stats["all"] for s in STORAGES)
    points = [100 * (c - e) for c, e in zip(compact.recall, exact.recall, strict=True)]

    def ratio(a: float, b: float) -> float:
        return a / b if b > 0 else (1.0 if a == b else np.inf)

    t_ratio, R_ratio = (
        ratio(compact.median_t, exact.median_t),
        ratio(compact.median_R, exact.median_R),
    )
    lines.append(
        f"{'ratio':<9}" + "".join(f" {p:>+12.1f}pt" for p in points)
        + f" {t_ratio:>8.3f}x {R_ratio:>7.3f}x "
        f"{ratio(runs['compact']['seconds'], runs['exact']['seconds']):>7.2f}x "
        f"{ratio(runs['compact']['bytes'], runs['exact']['bytes']):>6.3f}x"
    )  # fmt: skip
    loosest = evaluations["exact"].thresholds[-1]

    def wrong(storage: str, name: str) -> bool:
        t, R = evaluations[storage].errors[name]
        return not (t <= loosest[0] and R <= loosest[1])

    refined = [n for n, r in runs["compact"]["results"].items() if r.status == "refined"]
    regressions = [n for n in refined if wrong("compact", n) and not wrong("exact", n)]
    exact_wrong = [n for n in refined if wrong("exact", n)]
    statuses = sum(
        runs["compact"]["results"][n].status != runs["exact"]["results"][n].status for n in gt
    )
    lines.append(
        f"refined with compact: {len(refined)}; wrong with compact, right with exact: "
        f"{len(regressions)} {regressions}; exact's pose wrong: {len(exact_wrong)} {exact_wrong}; "
        f"status differs: {statuses}"
    )
    met = (
        all(abs(p) <= 1.0 for p in points)
        and abs(t_ratio - 1) <= 0.1
        and abs(R_ratio - 1) <= 0.1
        and not regressions
    )
    lines.append(f"targets (recall within 1 pt, medians within 10 %, no regression): {met}")
    lines.append(f"  {runs['compact']['describe']}")
    return "\n".join(lines), met


def demo_street(work: Path) -> tuple[str, bool]:
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.world import export_scene

    bench = export_scene(
        work / "demo", seed=0, num_db=40, queries_per_condition=10, conditions=("day", "night"),
        image_size=(640, 480),
    )  # fmt: skip
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    runs = {
        s: localize(bench.sfm, bench.images, bench.images, entries, work / f"demo-{s}.h5", s)
        for s in STORAGES
    }
    from dran_lightning.localization.evaluation import DEFAULT_THRESHOLDS

    return compare("dran demo's street (embedded model, width 0.25)", gt, DEFAULT_THRESHOLDS, runs)


def real_set(key: str, work: Path, every: int, max_size: int) -> tuple[str, bool]:
    from bench_real import stage_set

    staged = stage_set(key, work / key, every, max_size)
    root = staged.work
    runs = {
        s: localize(root / "sfm", root / "images", root / "images", staged.entries,
                    root / f"db-{s}.h5", s)
        for s in STORAGES
    }  # fmt: skip
    return compare(f"{staged.describe()} (embedded model)", staged.gt, staged.thresholds, runs)


def main() -> None:
    from bench_real import DATA, SETS, check_set

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sets", nargs="*", choices=sorted(SETS),
                   default=["temple", "fountain", "herzjesu", "tum"])  # fmt: skip
    p.add_argument("--max-size", type=int, default=640, help="real sets' longer image side")
    p.add_argument("--every", type=int, default=4, help="hold out every k-th image as a query")
    p.add_argument("--full-keyframes", type=int, default=100)
    p.add_argument("--skip-full-width", action="store_true")
    p.add_argument("--skip-demo", action="store_true")
    p.add_argument("--work", type=Path, default=None, help="working folder (default: temporary)")
    args = p.parse_args()
    for key in args.sets:
        check_set(key, DATA)
    import pycolmap

    pycolmap.logging.minloglevel = pycolmap.logging.WARNING
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        if not args.skip_full_width:
            print(full_width_bytes(work, args.full_keyframes), flush=True)
        outcomes = []
        if not args.skip_demo:
            table, met = demo_street(work)
            print(table, flush=True)
            outcomes.append(met)
        for key in args.sets:
            table, met = real_set(key, work, args.every, args.max_size)
            print(table, flush=True)
            outcomes.append(met)
        print(f"all accuracy targets met: {all(outcomes)}")


if __name__ == "__main__":
    main()
