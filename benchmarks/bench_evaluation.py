"""Benchmark of ``evaluate_poses`` (``dran evaluate``, ``dran benchmark``'s recall table) on many
synthetic queries, against the implementation it replaced, measured in the same run.

The queries are spread over ``--conditions`` folders (``query/c017/000123.png``); a tenth have no
estimate, the others an estimate a few centimetres and degrees off their ground truth. The
replaced implementation (``evaluate_before`` below, kept here as the baseline) looked every
estimated name up with ``list.index`` (quadratic in the number of queries) and built one boolean
mask per condition; the library's is linear apart from one sort of the condition names. Both
must give the same statistics: the run checks it.

Usage: ``python benchmarks/bench_evaluation.py [--queries 100000] [--conditions 30] [--repeats 3]``
(``--quick``: 20,000 queries).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from dran_lightning.io.lists import condition_of, normalize_qvec
from dran_lightning.localization.evaluation import (
    ALL,
    DEFAULT_THRESHOLDS,
    ConditionStats,
    evaluate_poses,
    pose_errors,
    rotation_matrices,
)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=100_000)
    parser.add_argument("--conditions", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="20,000 queries")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def synthetic_poses(num: int, conditions: int, seed: int) -> tuple[dict, dict]:
    """Ground truth of ``num`` queries and estimates of nine in ten of them."""
    rng = np.random.default_rng(seed)
    names = [f"query/c{i % conditions:03d}/{i:06d}.png" for i in range(num)]
    q_gt = normalize_qvec(rng.normal(size=(num, 4)))
    t_gt = rng.uniform(-50, 50, size=(num, 3))
    q = normalize_qvec(q_gt + rng.normal(scale=0.02, size=(num, 4)))
    t = t_gt + rng.normal(scale=0.3, size=(num, 3))
    gt = {n: (q_gt[i], t_gt[i]) for i, n in enumerate(names)}
    estimates = {n: (q[i], t[i]) for i, n in enumerate(names) if i % 10}
    return gt, estimates


def evaluate_before(gt, estimates, thresholds=DEFAULT_THRESHOLDS) -> dict[str, ConditionStats]:
    """The replaced implementation's statistics (its input checks and warnings left out)."""
    names = list(gt)
    found = [n for n in names if n in estimates]
    dt = np.full(len(names), np.inf)
    dR = np.full(len(names), 180.0)
    if found:
        idx = np.array([names.index(n) for n in found])
        q_gt = np.stack([gt[n][0] for n in found])
        t_gt = np.stack([gt[n][1] for n in found])
        q = np.stack([estimates[n][0] for n in found])
        t = np.stack([estimates[n][1] for n in found])
        dt[idx], dR[idx] = pose_errors(rotation_matrices(q_gt), t_gt, rotation_matrices(q), t)
    missing = np.array([n not in estimates for n in names])
    conditions = np.array([condition_of(n) for n in names])
    groups = [ALL, *sorted(set(conditions.tolist()))] if len(set(conditions)) > 1 else [ALL]
    stats = {}
    for cond in groups:
        sel = np.ones(len(names), bool) if cond == ALL else conditions == cond
        stats[cond] = ConditionStats(
            num_queries=int(sel.sum()),
            num_missing=int(missing[sel].sum()),
            recall=tuple(float(np.mean((dt[sel] <= t) & (dR[sel] <= r))) for t, r in thresholds),
            median_t=float(np.median(dt[sel])),
            median_R=float(np.median(dR[sel])),
        )
    return stats


def timed(fn, *args) -> tuple[float, object]:
    tic = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - tic, out


def main() -> None:
    args = parse_args()
    num = 20_000 if args.quick else args.queries
    gt, estimates = synthetic_poses(num, args.conditions, args.seed)
    print(f"{num} queries in {args.conditions} conditions, {len(estimates)} estimates")
    ours, before = [], []
    for _ in range(args.repeats):  # interleaved: the machine may be shared
        seconds, evaluation = timed(evaluate_poses, gt, estimates)
        ours.append(seconds)
        seconds, stats = timed(evaluate_before, gt, estimates)
        before.append(seconds)
        if stats != evaluation.stats:
            raise SystemExit("the two implementations disagree")
    t_ours, t_before = statistics.median(ours), statistics.median(before)
    print(f"evaluate_poses:         {t_ours:8.3f} s (median of {args.repeats})")
    print(f"replaced implementation: {t_before:8.3f} s")
    print(f"speed-up: {t_before / t_ours:.1f}x; the same statistics for all "
          f"{len(evaluation.stats)} groups")  # fmt: skip


if __name__ == "__main__":
    main()
