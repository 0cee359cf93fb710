"""A held-out suite for model selection: procedural streets that neither training nor ``dran demo``
renders, under the knobs that make localization hard, and optionally ``bench_real.py``'s real sets;
several checkpoints side by side.

The streets (`export_scene`, seeds ``SUITE_SEED`` + a street's own offset; training draws the
scenes 0.., 1,000,003.. and 2,000,003.., the demo seed 0, ``bench_scale.py`` 5,000,000..):

- ``plain``: the demo's rules (`QueryPerturbation()`, a 60 deg field of view for the keyframes
  and the queries), day and night: two streets of different layouts and a courtyard;
- ``hard``: two more streets, queries off the path by up to +-4 m, at heights of 1.0-2.6 m (the
  path is at 1.6 m), turned up to 23 deg from a keyframe's heading (the keyframes look along the
  street and 40 deg to either side: headings up to +-63 deg from the street's direction), with a
  focal length of 0.7 W against the keyframes' 0.9 W (W: image width in pixels); day, night and
  dusk (the world's conditions have no fog or rain).

Every view is ``--image-size`` (320x240). The rendered streets are cached under ``--cache``
(default ``outputs/bench_suite``, one folder per street and image size) and reused, and so are the
map databases, one per street and checkpoint (rebuilt when the checkpoint's weights change).

``--real`` also localizes ``bench_real.py``'s sets (map from the ground-truth poses of the
database images, every ``--every``-th image a query) with ``bench_real``'s staging and its
SIFT + PnP baseline; their recall thresholds are scaled to each scene as ``bench_real`` scales
them (fractions of the cameras' spread), not in metres.

Per checkpoint and per suite and condition the table gives the recall at the three thresholds
((0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg)), the median errors, the ``refined`` precision
(the share of the queries with status ``refined`` that are correct at the loosest threshold), the
reliable precision (the same for the poses flagged reliable) and the count of wrong poses flagged
reliable; ``--json FILE`` writes the same numbers and every query's errors. Usage::

    python benchmarks/bench_suite.py [--checkpoint A.ckpt B.ckpt ...] [--suites plain hard]
        [--real [--sets temple tum ...]] [--json FILE] [--quick]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dran_lightning.world import QueryPerturbation  # noqa: E402

#: seeds of the suite's scenes: SUITE_SEED + Street.seed; training, the demo and bench_scale
#: draw none of them (module docstring)
SUITE_SEED = 6_000_000
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
CACHE = ROOT / "outputs" / "bench_suite"
#: the hard suite's query offsets: lateral 0-4 m either side, height 1.0-2.6 m over a path at
#: 1.6 m, up to 23 deg from a keyframe heading (0 or +-40 deg from the street's direction)
HARD = QueryPerturbation(lateral=(0.0, 4.0), height=(-0.6, 1.0), yaw=(0.0, 23.0))


def fov_of_focal(focal: float) -> float:
    """The horizontal field of view (degrees) of a focal length of ``focal`` image widths."""
    return float(2 * np.degrees(np.arctan(0.5 / focal)))


@dataclass(frozen=True)
class Street:
    """One scene of the suite: ``export_scene`` of seed ``SUITE_SEED + seed``; ``focal`` and
    ``query_focal`` in image widths (None: the demo's 60 deg field of view, and the keyframes')."""

    name: str
    seed: int
    kind: str = "street"
    num_db: int = 24
    queries_per_condition: int = 12
    conditions: tuple[str, ...] = ("day", "night")
    perturbation: QueryPerturbation = field(default_factory=QueryPerturbation)
    focal: float | None = None
    query_focal: float | None = None

    def key(self, image_size: tuple[int, int]) -> str:
        """The cache folder's name: the street's name and a digest of all it depends on."""
        digest = hashlib.sha1(repr((self, tuple(image_size))).encode()).hexdigest()[:10]
        return f"{self.name}-{digest}"


_HARD = dict(
    conditions=("day", "night", "dusk"), perturbation=HARD, focal=0.9, query_focal=0.7
)  # fmt: skip
SUITES: dict[str, tuple[Street, ...]] = {
    "plain": (
        Street("plain-street-a", 0),
        Street("plain-street-b", 1),
        Street("plain-courtyard", 2, kind="courtyard", queries_per_condition=8),
    ),
    "hard": (Street("hard-street-a", 10, **_HARD), Street("hard-street-b", 11, **_HARD)),
    "quick": (Street("quick-street", 20, num_db=8, queries_per_condition=2),),
}


def render_street(street: Street, image_size: tuple[int, int], cache: Path) -> Path:
    """The folder of the street's keyframes, map and queries (`export_scene`'s layout), rendered
    into ``cache`` unless an earlier run finished it there."""
    from dran_lightning.world import export_scene

    root = cache / street.key(image_size)
    if not (root / "done").is_file():
        fov = 60.0 if street.focal is None else fov_of_focal(street.focal)
        query_fov = None if street.query_focal is None else fov_of_focal(street.query_focal)
        export_scene(
            root, seed=SUITE_SEED + street.seed, num_db=street.num_db,
            queries_per_condition=street.queries_per_condition, conditions=street.conditions,
            image_size=image_size, scene=street.kind, fov_deg=fov, query_fov_deg=query_fov,
            perturbation=street.perturbation,
        )  # fmt: skip
        (root / "done").write_text("")
    return root


def metrics(
    errors: Sequence[tuple[float, float]],
    statuses: Sequence[str],
    reliable: Sequence[bool],
    thresholds: Sequence[tuple[float, float]] = THRESHOLDS,
) -> dict:
    """Accuracy and precision of one group of queries.

    Args:
        errors: per query the translation and rotation (degrees) errors, (N, 2); a query
            without a pose has (inf, 180).
        statuses: per query its ``QueryStatus`` value (``"refined"``, ...), (N,).
        reliable: per query whether its pose is flagged reliable, (N,).
        thresholds: (translation, degrees) pairs, the loosest last.

    Returns:
        ``queries``; ``recall``: percent within each threshold pair; ``median_t``,
        ``median_R`` (None when infinite); ``refined`` and ``reliable``: the counts;
        ``refined_precision`` and ``reliable_precision``: the percent of them correct at the
        loosest threshold (None when there are none); ``wrong_reliable``: the reliable poses
        that are not.
    """
    e = np.asarray(errors, dtype=float).reshape(-1, 2)
    if len(e) == 0 or len(statuses) != len(e) or len(reliable) != len(e):
        raise ValueError(
            f"metrics needs as many statuses and reliable flags as errors, at least one: got "
            f"{len(e)} errors, {len(statuses)} statuses, {len(reliable)} flags"
        )
    correct = [(e[:, 0] <= t) & (e[:, 1] <= r) for t, r in thresholds]
    refined = np.array([s == "refined" for s in statuses])
    flagged = np.asarray(reliable, dtype=bool)

    def precision(kept: np.ndarray) -> float | None:
        return float(100 * correct[-1][kept].mean()) if kept.any() else None

    def median(x: np.ndarray) -> float | None:
        m = float(np.median(x))
        return m if math.isfinite(m) else None

    return {
        "queries": len(e),
        "recall": [float(100 * c.mean()) for c in correct],
        "median_t": median(e[:, 0]),
        "median_R": median(e[:, 1]),
        "refined": int(refined.sum()),
        "refined_precision": precision(refined),
        "reliable": int(flagged.sum()),
        "reliable_precision": precision(flagged),
        "wrong_reliable": int((flagged & ~correct[-1]).sum()),
    }


def localize(localizer, sfm: Path, images: Path, database: Path, entries, gt, thresholds):
    """Localize ``entries`` on the map ``sfm`` (its map database at ``database``): per query a
    record of its condition (the image's folder), errors, status, reliable flag and the PnP
    inliers and inlier share its confidence holds (None without a PnP pose)."""
    from dran_lightning.localization import evaluate_poses

    localizer.load_map(sfm, images, database, rebuild=True, progress=False)
    results = localizer.localize_list(entries, images)
    estimates = {r.name: r.colmap_pose() for r in results if r.q_from_world is not None}
    errors = evaluate_poses(gt, estimates, thresholds).errors
    return [
        {
            "name": r.name,
            "condition": Path(r.name).parent.name,
            "t": errors[r.name][0],
            "R": errors[r.name][1],
            "status": str(r.status.value),
            "reliable": bool(r.reliable),
            "inliers": None if r.confidence is None else r.confidence.num_inliers,
            "inlier_ratio": None if r.confidence is None else r.confidence.inlier_ratio,
        }
        for r in results
    ]


def checkpoint_label(checkpoint: str, embedded: str) -> str:
    """A checkpoint's part of a database file name: its stem and a digest of its path."""
    if checkpoint == embedded:
        return embedded
    digest = hashlib.sha1(str(Path(checkpoint).resolve()).encode()).hexdigest()[:8]
    return f"{Path(checkpoint).stem}-{digest}"


def run_streets(args, bench_real) -> tuple[list[dict], dict]:
    """Every street of the chosen suites with every checkpoint: the per-query records (with
    their checkpoint, suite and street) and the thresholds per suite."""
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer

    streets = [(suite, s) for suite in args.suites for s in SUITES[suite]]
    tic = time.perf_counter()
    rendered = {s.name: render_street(s, args.image_size, args.cache) for _, s in streets}
    print(f"{len(streets)} streets ready in {time.perf_counter() - tic:.0f} s under {args.cache}")
    records = []
    for checkpoint in args.checkpoint:
        tic = time.perf_counter()
        path = None if checkpoint == bench_real.EMBEDDED else checkpoint
        localizer = Localizer.from_checkpoint(path, **bench_real.lm_options(args))
        label = checkpoint_label(checkpoint, bench_real.EMBEDDED)
        for suite, street in streets:
            root = rendered[street.name]
            entries = read_query_list(root / "queries_with_intrinsics.txt")
            gt = read_poses(root / "gt_poses.txt")
            rows = localize(
                localizer, root / "sfm", root / "images", root / f"db-{label}.h5", entries, gt,
                THRESHOLDS,
            )  # fmt: skip
            extra = {"checkpoint": checkpoint, "suite": suite, "street": street.name}
            records += [{**extra, **row} for row in rows]
        print(f"{checkpoint}: streets localized in {time.perf_counter() - tic:.0f} s", flush=True)
    return records, {suite: THRESHOLDS for suite in args.suites}


def run_real(args, bench_real) -> tuple[list[dict], dict]:
    """``bench_real``'s sets: staged once each, localized by every checkpoint and by SIFT + PnP
    (whose poses are never refined nor reliable)."""
    import pycolmap

    from dran_lightning.localization import Localizer

    pycolmap.logging.minloglevel = pycolmap.logging.WARNING  # COLMAP's progress lines
    records, thresholds = [], {}
    for key in args.sets:
        suite = f"real/{key}"
        with tempfile.TemporaryDirectory() as tmp:
            staged = bench_real.stage_set(key, Path(tmp), args.every, args.max_size, args.data)
            print(f"== {staged.describe()}", flush=True)
            thresholds[suite] = tuple(staged.thresholds)
            for i, checkpoint in enumerate(args.checkpoint):
                path = None if checkpoint == bench_real.EMBEDDED else checkpoint
                localizer = Localizer.from_checkpoint(path, **bench_real.lm_options(args))
                rows = localize(
                    localizer, staged.work / "sfm", staged.work / "images",
                    staged.work / f"db_{i}.h5", staged.entries, staged.gt, staged.thresholds,
                )  # fmt: skip
                extra = {"checkpoint": checkpoint, "suite": suite}
                records += [{**extra, **r, "condition": ""} for r in rows]  # one group per set
            evaluation, _ = bench_real.localize_sift(staged)
            for name, (t, R) in evaluation.errors.items():
                status = "pnp_only" if math.isfinite(t) else "failed"
                records.append(
                    {"checkpoint": bench_real.SIFT, "suite": suite, "name": name, "condition": "",
                     "t": t, "R": R, "status": status, "reliable": False}
                )  # fmt: skip
    return records, thresholds


def summarize(records: list[dict], thresholds: dict) -> list[dict]:
    """`metrics` per checkpoint, suite and condition (``all``: the suite's queries together),
    suites and checkpoints in the order they first appear."""
    rows = []
    for suite in dict.fromkeys(r["suite"] for r in records):
        in_suite = [r for r in records if r["suite"] == suite]
        conditions = list(dict.fromkeys(r["condition"] for r in in_suite if r["condition"]))
        for condition in [*conditions, "all"]:
            for checkpoint in dict.fromkeys(r["checkpoint"] for r in in_suite):
                group = [
                    r
                    for r in in_suite
                    if r["checkpoint"] == checkpoint and condition in ("all", r["condition"])
                ]
                numbers = metrics(
                    [(r["t"], r["R"]) for r in group], [r["status"] for r in group],
                    [r["reliable"] for r in group], thresholds[suite],
                )  # fmt: skip
                rows.append(
                    {"checkpoint": checkpoint, "suite": suite, "condition": condition, **numbers}
                )
    return rows


def table(rows: list[dict]) -> str:
    """The fixed-width table of `summarize`'s rows (recall and precision in percent)."""

    def cell(x, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    heads = "".join(f" {f'{t:g}m,{r:g}d':>10}" for t, r in THRESHOLDS)
    lines = [
        f"{'suite/condition':<20} {'checkpoint':<24} {'n':>4}{heads} {'med t m':>8} "
        f"{'med R d':>8} {'refined':>7} {'prec %':>6} {'reliable':>8} {'prec %':>6} "
        f"{'wrong rel':>9}"
    ]
    for r in rows:
        recall = "".join(f" {x:>9.1f}%" for x in r["recall"])
        lines.append(
            f"{r['suite'] + '/' + r['condition']:<20} {r['checkpoint'][-24:]:<24} "
            f"{r['queries']:>4}{recall} {cell(r['median_t'], '.3f'):>8} "
            f"{cell(r['median_R'], '.2f'):>8} {r['refined']:>7} "
            f"{cell(r['refined_precision'], '.1f'):>6} {r['reliable']:>8} "
            f"{cell(r['reliable_precision'], '.1f'):>6} {r['wrong_reliable']:>9}"
        )
    if any(r["suite"].startswith("real/") for r in rows):
        lines.append(
            "real/*: recall thresholds scaled to the scene as in bench_real.py "
            "(0.01, 0.025, 0.1 x the cameras' spread), medians in metres"
        )
    return "\n".join(lines)


def parse(argv: list[str] | None, bench_real) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--checkpoint", nargs="+", default=[bench_real.EMBEDDED],
        help=f"checkpoints side by side ('{bench_real.EMBEDDED}': the embedded weights)",
    )  # fmt: skip
    p.add_argument("--suites", nargs="+", choices=sorted(SUITES), default=["plain", "hard"])
    p.add_argument("--image-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--cache", type=Path, default=CACHE, help="rendered streets, map databases")
    p.add_argument("--json", type=Path, help="write the table's numbers and every query here")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--quick", action="store_true", help="the quick suite alone (one tiny street)")
    p.add_argument("--real", action="store_true", help="also bench_real.py's real sets")
    p.add_argument(
        "--sets", nargs="+", choices=sorted(bench_real.SETS),
        default=["temple", "fountain", "herzjesu", "tum"],
    )  # fmt: skip
    p.add_argument("--every", type=int, default=4, help="real sets: every k-th image a query")
    p.add_argument("--max-size", type=int, default=1024, help="real sets: longer image side")
    p.add_argument("--data", type=Path, default=bench_real.DATA, help="real sets' folder")
    bench_real.add_lm_arguments(p)
    args = p.parse_args(argv)
    args.image_size = tuple(args.image_size)
    if args.quick:
        args.suites, args.sets, args.max_size = ["quick"], ["temple"], 640
    return args


def main(argv: list[str] | None = None) -> int:
    import bench_real  # this script's folder, on sys.path when it runs
    import bench_scale
    import torch

    from dran_lightning import hardware

    args = parse(argv, bench_real)
    if args.real:
        for key in args.sets:
            bench_real.check_set(key, args.data)
    if args.threads:
        torch.set_num_threads(args.threads)
    hardware.retain_freed_memory()  # the allocator the dran command sets up
    tic = time.perf_counter()
    records, thresholds = run_streets(args, bench_real)
    if args.real:
        more, real_thresholds = run_real(args, bench_real)
        records, thresholds = records + more, {**thresholds, **real_thresholds}
    rows = summarize(records, thresholds)
    seconds = time.perf_counter() - tic
    cpu = f"{bench_scale.cpu_name()}, {torch.get_num_threads()} threads"
    print(f"\n{cpu}; LM {bench_real.describe_lm(args)}; {seconds:.0f} s in all")
    print(table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        report = {
            "cpu": cpu, "seconds": seconds, "image_size": list(args.image_size),
            "checkpoints": args.checkpoint, "thresholds": thresholds, "rows": rows,
            "queries": [{**r, "t": r["t"] if math.isfinite(r["t"]) else None} for r in records],
        }  # fmt: skip
        args.json.write_text(json.dumps(report, indent=1, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
