"""Study of the ratio test of the sparse-to-dense matching on the demo benchmark.

Our default centres the hypercolumns by the query map's mean before the correlation and then
applies the reference's test (accept when ``0.81 * best >= k-th best``) at a smaller rank,
``k = int(0.003 h w)`` where the reference has ``int(0.12 h w)``. This script measures, with
the embedded model on the benchmark ``dran demo`` renders (40 day keyframes, 10 day + 10 night
queries, 640x480, the same seed), what that test and alternatives accept and reject, and what
each gives end to end:

- per test, over every point of the 5 retrieved candidates of every query: the acceptance rate,
  the precision (accepted matches that are correct), the sensitivity (correct matches accepted)
  and the specificity (wrong matches rejected). A match is correct when the 3D point projects
  into the query at its ground-truth pose within ``--tolerance`` pixels of the matched cell's
  centre;
- per test, the localization recall at (0.25 m, 2 deg) / (0.5 m, 5 deg) / (5 m, 10 deg) and the
  median errors after PnP (R+P) and after the LM refinement (R+P+A), with the rest of our
  pipeline unchanged: one match per query cell (``best_per_cell``), pycolmap PnP gated at 12
  matches and 12 inliers with 12 px at 1024 px, the most inliers winning, and the demo's LM
  settings (30 iterations, damping 1e-2).

The tests are prototyped here on the similarity rows (``matching.py`` is untouched): the
reference's rank test on raw and on centred cosines at several factors, Lowe's ratio against the
best cell outside a neighbourhood of the best one, and mutual nearest neighbours. Usage::

    python benchmarks/bench_ratio_test.py                 # the demo benchmark (about 3 minutes)
    python benchmarks/bench_ratio_test.py --quick         # 16 keyframes, 4 + 4 queries, 320x240

Results go to ``<output>/ratio_test.json`` and a Markdown table is printed
(``--table <output>/ratio_test.json`` prints it again).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import demo_benchmark
import numpy as np
import torch
import torch.nn.functional as F
from demo_benchmark import DAY, NIGHT
from tqdm import tqdm

sys.path.insert(0, str(demo_benchmark.ROOT))

RATIO2 = 0.9**2
FACTORS = (0.12, 0.01, 0.006, 0.003, 0.001)
RADII = (2,)
NUM_CANDIDATES = 5


@dataclass(frozen=True)
class Rows:
    """Statistics of the similarity rows of one candidate's N points against the query cells.

    Attributes:
        best: ``(N,)`` best similarity; cell: ``(N,)`` its flat cell index.
        kth: factor -> ``(N,)`` the ``int(factor h w)``-th best similarity.
        outside: radius -> ``(N,)`` the best similarity of the cells more than ``radius`` cells
            (Chebyshev) from the best one.
        mutual: ``(N,)`` the best cell's best point (over the candidate's points) is this one.
    """

    best: torch.Tensor
    cell: torch.Tensor
    kth: dict[float, torch.Tensor]
    outside: dict[int, torch.Tensor]
    mutual: torch.Tensor


def row_statistics(sim: torch.Tensor, h: int, w: int) -> Rows:
    """:class:`Rows` of a ``(N, h w)`` similarity block."""
    best, cell = sim.max(dim=1)
    ks = {f: max(1, int(f * h * w)) for f in FACTORS}
    top = sim.topk(max(ks.values()), dim=1).values
    kth = {f: top[:, k - 1] for f, k in ks.items()}
    dy = (torch.arange(h)[None] - torch.div(cell, w, rounding_mode="floor")[:, None]).abs()
    dx = (torch.arange(w)[None] - (cell % w)[:, None]).abs()
    outside = {}
    for r in RADII:
        window = ((dy <= r)[:, :, None] & (dx <= r)[:, None, :]).flatten(1)  # (N, h w)
        outside[r] = sim.masked_fill(window, -torch.inf).amax(dim=1)
    best_point = sim.argmax(dim=0)  # per cell, over the candidate's points
    mutual = best_point[cell] == torch.arange(len(sim))
    return Rows(best, cell, kth, outside, mutual)


def similarities(ref: torch.Tensor, query: torch.Tensor, centred: bool) -> torch.Tensor:
    """``(N, h w)`` cosines of reference samples ``(N, C)`` with the query cells ``(C, h, w)``,
    raw (the reference) or both sides centred by the query map's mean and re-normalised (ours)."""
    cells = query.flatten(1).T  # (h w, C)
    if centred:
        mean = cells.mean(dim=0)
        cells, ref = F.normalize(cells - mean, dim=1), F.normalize(ref - mean, dim=1)
    return ref @ cells.T


#: name -> (similarity, test on the rows)
TESTS: dict[str, tuple[str, Callable[[Rows], torch.Tensor]]] = {
    "none (accept every point)": ("centred", lambda r: torch.ones_like(r.mutual)),
    "reference: raw cosines, k = 0.12 hw": ("raw", lambda r: RATIO2 * r.best >= r.kth[0.12]),
    **{
        f"{'ours: ' if f == 0.003 else ''}centred, k = {f:g} hw": (
            "centred",
            lambda r, f=f: RATIO2 * r.best >= r.kth[f],
        )
        for f in FACTORS
    },
    **{
        f"centred, Lowe 0.9 outside {radius} cell{'s' if radius > 1 else ''}": (
            "centred",
            lambda r, radius=radius: RATIO2 * r.best >= r.outside[radius],
        )
        for radius in RADII
    },
    "centred, mutual nearest neighbours": ("centred", lambda r: r.mutual),
}


def table(report: dict) -> str:
    """The Markdown table of a report (``ratio_test.json``)."""

    def pose(setting: dict) -> str:
        day, night = setting[DAY], setting[NIGHT]
        return (
            f"{day['recall'][0]:.0f} / {night['recall'][0]:.0f} % "
            f"| {100 * day['median_t']:.1f} cm {day['median_R']:.2f} deg / "
            f"{100 * night['median_t']:.1f} cm {night['median_R']:.2f} deg"
        )

    points, correct = report["points"], report["correct"]
    lines = [
        f"{points} candidate points of {report['queries']} queries, {correct} correct "
        f"({100 * correct / points:.1f} %) at {report['tolerance_px']:g} px",
        "",
        "| test | accepted (day / night) | precision | sensitivity | specificity "
        "| R+P day / night at (0.25 m, 2 deg) | R+P median day / night "
        "| R+P+A day / night | R+P+A median day / night |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in report["tests"].items():
        by = row["acceptance_by_condition"]
        lines.append(
            f"| {name} | {row['acceptance']:.1f} % ({by[DAY]:.1f} / {by[NIGHT]:.1f}) "
            f"| {row['precision']:.1f} % | {row['sensitivity']:.1f} % "
            f"| {row['specificity']:.1f} % | {pose(row['R+P'])} | {pose(row['R+P+A'])} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    demo_benchmark.add_arguments(parser, "bench_ratio_test", "ratio_test.json")
    parser.add_argument("--tolerance", type=float, default=8.0, help="correct match, pixels")
    args = parser.parse_args()
    if demo_benchmark.printed_table(args, table):
        return 0

    from dran_lightning import hardware
    from dran_lightning.geometry import Pose
    from dran_lightning.io.images import read_image
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer, evaluate_poses
    from dran_lightning.localization.features import prepare_image
    from dran_lightning.localization.matching import best_per_cell
    from dran_lightning.localization.pnp import estimate_pose_pnp
    from dran_lightning.localization.refine import refine_pose
    from dran_lightning.localization.rerank import PNP_REFERENCE_SIZE

    out = args.output
    tic = time.perf_counter()
    bench = demo_benchmark.render(args)
    print(f"benchmark rendered in {time.perf_counter() - tic:.0f} s: {bench.root}")
    hardware.retain_freed_memory()  # the allocator the dran command sets up
    loc = Localizer.from_checkpoint(None, mode="full", lm_iters=30, lm_damping=1e-2)
    loc.load_map(bench.sfm, bench.images, out / "database.h5")
    db = loc.database
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)

    counts = {name: np.zeros(4, dtype=np.int64) for name in TESTS}  # TP, FP, FN, TN
    per_condition = {name: {} for name in TESTS}
    estimates = {name: {"R+P": {}, "R+P+A": {}} for name in TESTS}
    points = 0
    for entry in tqdm(entries, desc="queries", unit="query"):
        condition = entry.condition
        tensor, camera = prepare_image(read_image(bench.images / entry.name), entry.camera())
        with torch.no_grad():
            net_out = loc.model.extractor(
                tensor[None].contiguous(memory_format=torch.channels_last),  # as the localizer
                outputs=("global", "hypercolumn", "features"),
            )
        query = net_out.hypercolumn[0]
        h, w = query.shape[-2:]
        scores = db.global_descriptors @ net_out.global_descriptor[0]
        candidates = torch.topk(scores, NUM_CANDIDATES).indices.tolist()
        q_gt = Pose.from_colmap(*(torch.from_numpy(x) for x in gt[entry.name]))
        max_error = 12.0 * float(camera.size.max()) / PNP_REFERENCE_SIZE
        stats = {name: {"accepted": 0, "points": 0} for name in TESTS}
        problems = {name: [] for name in TESTS}
        for index in candidates:
            kf = db.keyframe(index)
            rows = {
                kind: row_statistics(similarities(kf.hypercolumn, query, kind == "centred"), h, w)
                for kind in ("raw", "centred")
            }
            p_true, visible = camera.project(q_gt.transform(kf.p3d))
            points += len(kf.p3d)
            for name, (kind, test) in TESTS.items():
                r = rows[kind]
                accept = test(r)
                p2d = torch.stack([r.cell % w, r.cell // w], -1).double() * 4 + 1.5
                correct = visible & ((p2d - p_true).norm(dim=1) <= args.tolerance)
                counts[name] += [
                    int((accept & correct).sum()), int((accept & ~correct).sum()),
                    int((~accept & correct).sum()), int((~accept & ~correct).sum()),
                ]  # fmt: skip
                stats[name]["accepted"] += int(accept.sum())
                stats[name]["points"] += len(accept)
                keep = accept.clone()
                index_kept = keep.nonzero().squeeze(1)
                keep[index_kept[~best_per_cell(r.cell[accept], r.best[accept])]] = False
                problems[name].append((index, p2d[keep], kf.p3d[keep]))
        features = [f[0] for f in net_out.features]
        confidences = [c[0] for c in net_out.confidences]
        refined_cache = {}
        for name in TESTS:
            results = [
                (index, estimate_pose_pnp(p2d, p3d, camera, max_error=max_error))
                for index, p2d, p3d in problems[name]
            ]
            ranked = sorted((x for x in results if x[1].success), key=lambda x: -x[1].num_inliers)
            # as the localizer: the PnP pose, else the top-1 keyframe's against all candidates
            if ranked:
                pose, observers = ranked[0][1].q_from_world, [ranked[0][0]]
            else:
                pose, observers = db.poses[candidates[0]], candidates
            key = (tuple(observers), pose.R.numpy().tobytes(), pose.t.numpy().tobytes())
            if key not in refined_cache:  # tests with the same PnP outcome share the LM run
                refined_cache[key] = refine_pose(
                    loc.optimizers, [db.keyframe(i) for i in observers], features, confidences,
                    camera, pose,
                )[0]  # fmt: skip
            refined = refined_cache[key]
            estimates[name]["R+P"][entry.name] = pose
            estimates[name]["R+P+A"][entry.name] = pose if refined is None else refined
            bucket = per_condition[name].setdefault(condition, [0, 0])
            bucket[0] += stats[name]["accepted"]
            bucket[1] += stats[name]["points"]

    report = {"points": points, "queries": len(entries), "tests": {}}
    for name in TESTS:
        tp, fp, fn, tn = counts[name].tolist()
        row = {
            "acceptance": 100 * (tp + fp) / max(1, tp + fp + fn + tn),
            "acceptance_by_condition": {
                c: 100 * a / max(1, n) for c, (a, n) in per_condition[name].items()
            },
            "precision": 100 * tp / max(1, tp + fp),
            "sensitivity": 100 * tp / max(1, tp + fn),
            "specificity": 100 * tn / max(1, tn + fp),
        }
        for setting, poses in estimates[name].items():
            colmap = {n: tuple(x.numpy() for x in p.to_colmap()) for n, p in poses.items()}
            row[setting] = demo_benchmark.recall_row(evaluate_poses(gt, colmap))
        report["tests"][name] = row
    report["correct"] = int(counts["none (accept every point)"][0])
    report["tolerance_px"] = args.tolerance
    out.mkdir(parents=True, exist_ok=True)
    (out / "ratio_test.json").write_text(json.dumps(report, indent=1))
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
