"""Our default against the reference preset on the demo benchmark.

Renders the benchmark ``dran demo`` localizes (40 day keyframes, 10 day + 10 night queries,
640x480, seed 0), then localizes it in mode R+P+A with the embedded weights under each preset
(``ours``, ``reference``; the demo's LM settings for both: 30 iterations, fixed damping 1e-2) and
prints, per preset and condition:

- the recall at (0.25 m, 2 deg) / (0.5 m, 5 deg) / (5 m, 10 deg) of the refined poses (R+P+A)
  and of the initial PnP poses (R+P, ``QueryResult.q_from_world_init``), their median errors;
- the median seconds per query (``QueryResult.timings["total"]``, the map database built);
- the ratio test's acceptance rate: matches that pass it (before ``unique_cells``) among the
  points of the 5 candidates of each query, with the preset's test.

With ``--gate`` it also measures what the PnP inlier-ratio gate (``pnp_min_inlier_ratio``, ours
only) decides on: per query, the best share of inliers among its matches over the candidates
whose PnP passes the other gates (``pnp_min_inliers``), with the gate off, for the queries whose
PnP pose is correct (within 5 m, 10 deg), those whose pose is wrong, and junk made of every query
image (uniform noise, mirrored left-right, upside down).

Usage::

    python benchmarks/bench_presets.py [--gate]      # about 10 minutes on a 2-core CPU
    python benchmarks/bench_presets.py --quick       # 16 keyframes, 4 + 4 queries, 320x240

Results go to ``<output>/presets.json`` (``--table <output>/presets.json`` prints the table
again).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import demo_benchmark
import numpy as np
import torch
from demo_benchmark import DAY, NIGHT
from tqdm import tqdm

sys.path.insert(0, str(demo_benchmark.ROOT))

COMPARED = ("ours", "reference")
DEMO_LM = {"lm_iters": 30, "lm_damping": 1e-2}
JUNK = ("noise", "mirrored", "upside down")
STATUSES = ("refined", "pnp_only", "retrieval_only", "failed")
#: ``--ablation``: the reference preset with one group of its choices made as ours. The pad is
#: left out (the embedded model's training pad is the reference's 2) and so is the resize (the
#: same image at 640x480).
ABLATIONS = {
    "ratio test": ("ratio_factor", "center_hypercolumns", "unique_cells"),
    "match pixel": ("match_pixel",),
    "PnP": ("pnp_backend", "pnp_scale_error", "pnp_min_matches", "pnp_min_inliers",
            "pnp_min_inlier_ratio"),
    "point set": ("point_set",),
    "retrieval": ("multiscale", "whitening", "retrieval_top_k"),
}  # fmt: skip


def junk_images(image: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "noise": rng.random(image.shape).astype(np.float32),
        "mirrored": np.ascontiguousarray(image[:, ::-1]),
        "upside down": np.ascontiguousarray(image[::-1]),
    }


class Probe:
    """The query-side steps of a localizer repeated with public functions: the query's
    hypercolumn, the ratio test's acceptance over candidates and their PnPs."""

    def __init__(self, localizer):
        self.loc = localizer

    @torch.no_grad()
    def hypercolumn(self, image: np.ndarray, camera):
        from dran_lightning.localization.features import prepare_image

        options = self.loc.database.options
        tensor, camera = prepare_image(image, camera, options.resize_max, options.resize)
        out = self.loc.model.extractor(
            tensor[None].contiguous(memory_format=torch.channels_last),  # as the localizer
            outputs=("hypercolumn",),
            hypercolumn=self.loc.options.hypercolumn,
        )
        return out.hypercolumn[0], camera

    def acceptance(self, hypercolumn, camera, candidates) -> tuple[int, int]:
        """(points passing the ratio test, points) over the candidates' points."""
        from dran_lightning.localization.rerank import candidate_matches

        db = self.loc.database
        options = dataclasses.replace(self.loc.options, unique_cells=False)
        matches = candidate_matches(db, candidates, hypercolumn, camera, options)
        return sum(len(p) for p, _ in matches), sum(len(db.keyframe(i).p3d) for i in candidates)

    def pnps(self, hypercolumn, camera, candidates) -> list:
        """Per candidate, its PnP with every gate but the inlier-ratio one: (inliers, matches,
        pose or None when it fails those gates)."""
        from dran_lightning.localization.rerank import candidate_matches, rerank

        options = dataclasses.replace(self.loc.options, pnp_min_inlier_ratio=0.0)
        matches = candidate_matches(self.loc.database, candidates, hypercolumn, camera, options)
        reranking = rerank(candidates, matches, camera, options)
        return [
            (c.pnp.num_inliers, c.pnp.num_matches, c.pnp.q_from_world if c.pnp.success else None)
            for c in reranking.candidates
        ]


def correct(pose, gt_pose) -> bool:
    """Within (5 m, 10 deg) of the ground truth (qvec, tvec)."""
    from dran_lightning.localization.evaluation import pose_errors, rotation_matrices

    q, t = (x.numpy() for x in pose.to_colmap())
    dt, dR = pose_errors(
        rotation_matrices(np.asarray(gt_pose[0], float)[None]), np.asarray(gt_pose[1], float)[None],
        rotation_matrices(q[None]), t[None],
    )  # fmt: skip
    return bool(dt[0] <= 5 and dR[0] <= 10)


#: The gates the study sweeps: an inlier share (``pnp_min_inlier_ratio``) and an inlier count.
RATIO_GATES = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)
COUNT_GATES = (12, 20, 30, 40, 60)


def gate_outcomes(images: list[dict], min_ratio: float, min_inliers: int) -> dict[str, int]:
    """What a gate makes of the study's images: for the queries, the candidate with most
    inliers among those passing gives a correct pose, a wrong one or none; junk images get a
    pose (wrongly) or none."""
    out = {"correct": 0, "wrong": 0, "no pose": 0, "junk with a pose": 0, "junk": 0}
    for image in images:
        passing = [
            c for c in image["candidates"]
            if c[2] is not None and c[0] >= min_inliers and c[0] >= min_ratio * c[1]
        ]  # fmt: skip
        if image["kind"] in JUNK:
            out["junk"] += 1
            out["junk with a pose"] += bool(passing)
        elif not passing:
            out["no pose"] += 1
        else:
            out["correct" if max(passing, key=lambda c: c[0])[2] else "wrong"] += 1
    return out


def ours_values(group: str) -> dict:
    """Our default values of the fields of an :data:`ABLATIONS` group."""
    from dran_lightning.localization import DatabaseOptions, LocalizerOptions

    ours = {**dataclasses.asdict(DatabaseOptions()), **dataclasses.asdict(LocalizerOptions())}
    return {field: ours[field] for field in ABLATIONS[group]}


def run_preset(name: str, bench, out: Path, gate: bool, changes: dict | None = None) -> dict:
    from dran_lightning import hardware
    from dran_lightning.io.images import read_image
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer, evaluate_poses

    hardware.retain_freed_memory()  # the allocator the dran command sets up
    loc = Localizer.from_checkpoint(None, preset=name, mode="full", **DEMO_LM, **(changes or {}))
    tic = time.perf_counter()
    # one database per set of database options (the ablations share them)
    key = json.dumps(dataclasses.asdict(loc.database_options()), sort_keys=True)
    database = out / f"database_{hashlib.sha256(key.encode()).hexdigest()[:12]}.h5"
    loc.load_map(bench.sfm, bench.images, database)
    database_seconds = time.perf_counter() - tic
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    results = loc.localize_list(entries, bench.images, progress=True)
    probe, index = Probe(loc), {n: i for i, n in enumerate(loc.database.names)}
    pnp_only = loc.with_options(mode="R+P")  # the retrieval of junk images
    accepted = {DAY: [0, 0], NIGHT: [0, 0]}
    study = []
    rng = np.random.default_rng(0)
    for entry, result in tqdm(list(zip(entries, results)), desc=f"{name}: ratio test", unit="q"):
        image = read_image(bench.images / entry.name)
        hypercolumn, camera = probe.hypercolumn(image, entry.camera())
        candidates = [index[n] for n in result.retrieved[: loc.options.num_candidates]]
        counts = probe.acceptance(hypercolumn, camera, candidates)
        accepted[entry.condition] = [a + b for a, b in zip(accepted[entry.condition], counts)]
        if not gate:
            continue
        pnps = probe.pnps(hypercolumn, camera, candidates)
        study.append({"kind": entry.condition, "candidates": [
            (n, m, None if pose is None else correct(pose, gt[entry.name])) for n, m, pose in pnps
        ]})  # fmt: skip
        for what, picture in junk_images(image, rng).items():
            retrieved = pnp_only.localize(picture, entry.camera(), entry.name).retrieved
            top = [index[n] for n in retrieved[: loc.options.num_candidates]]
            hypercolumn, camera = probe.hypercolumn(picture, entry.camera())
            pnps = probe.pnps(hypercolumn, camera, top)
            study.append({"kind": what, "candidates": [
                (n, m, None if pose is None else False) for n, m, pose in pnps
            ]})  # fmt: skip
    refined = {r.name: r.colmap_pose() for r in results if r.q_from_world is not None}
    initial = {
        r.name: tuple(x.numpy() for x in r.q_from_world_init.to_colmap())
        for r in results
        if r.q_from_world_init is not None
    }
    seconds = [r.timings["total"] for r in results if r.status != "failed"]
    return {
        "R+P+A": demo_benchmark.recall_row(evaluate_poses(gt, refined)),
        "R+P": demo_benchmark.recall_row(evaluate_poses(gt, initial)),
        "statuses": {s: sum(str(r.status) == s for r in results) for s in STATUSES},
        "median_seconds": float(np.median(seconds)) if seconds else None,
        "database_seconds": database_seconds,
        "acceptance": {c: 100 * a / max(1, n) for c, (a, n) in accepted.items()},
        "acceptance_all": 100
        * sum(a for a, _ in accepted.values())
        / max(1, sum(n for _, n in accepted.values())),
        **({"gate_study": study} if gate else {}),
    }


def table(report: dict) -> str:
    """The Markdown table of a report (``presets.json``)."""

    def cell(setting: dict, condition: str) -> str:
        s = setting[condition]
        recall = " / ".join(f"{r:.0f}" for r in s["recall"])
        return f"{recall} % | {100 * s['median_t']:.1f} cm {s['median_R']:.2f}°"

    lines = [
        "| preset | R+P+A day: recall | median | R+P+A night | median | R+P day | median "
        "| R+P night | median | median s / query | ratio test accepts (day / night) |",
        "| --- " * 11 + "|",
    ]
    for name, row in report["presets"].items():
        by = row["acceptance"]
        lines.append(
            f"| {name} | {cell(row['R+P+A'], DAY)} | {cell(row['R+P+A'], NIGHT)} "
            f"| {cell(row['R+P'], DAY)} | {cell(row['R+P'], NIGHT)} "
            f"| {row['median_seconds']:.2f} | {row['acceptance_all']:.1f} % "
            f"({by[DAY]:.1f} / {by[NIGHT]:.1f}) |"
        )
    for name, row in report["presets"].items():
        if "gate_study" not in row:
            continue
        images = row["gate_study"]
        lines += ["", f"{name}: PnP gates on {len(images)} images (queries and junk made of them)",
                  "", "| gate | correct PnP poses | wrong | none | junk with a pose |",
                  "| --- | --- | --- | --- | --- |"]  # fmt: skip
        gates = [(g, 12) for g in RATIO_GATES] + [(0.0, n) for n in COUNT_GATES[1:]]
        for ratio, count in gates:
            o = gate_outcomes(images, ratio, count)
            lines.append(
                f"| inliers >= {count}, share >= {ratio:g} | {o['correct']} | {o['wrong']} "
                f"| {o['no pose']} | {o['junk with a pose']} of {o['junk']} |"
            )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    demo_benchmark.add_arguments(parser, "bench_presets", "presets.json")
    parser.add_argument("--gate", action="store_true", help="inlier shares of the PnP gate")
    parser.add_argument("--presets", nargs="*", default=list(COMPARED))
    parser.add_argument(
        "--ablation", nargs="*", choices=list(ABLATIONS),
        help="the reference with each group of ours (no group named: all of them)",
    )  # fmt: skip
    args = parser.parse_args()
    if demo_benchmark.printed_table(args, table):
        return 0
    out, bench = args.output, demo_benchmark.render(args)
    report = {"seed": args.seed, "quick": args.quick, "presets": {}}
    runs = [(name, name, {}) for name in args.presets]
    if args.ablation is not None:
        groups = args.ablation or list(ABLATIONS)
        runs += [(f"reference, ours: {g}", "reference", ours_values(g)) for g in groups]
    for label, preset, changes in runs:
        gate = args.gate and preset == "ours"
        report["presets"][label] = run_preset(preset, bench, out, gate, changes)
        out.mkdir(parents=True, exist_ok=True)
        (out / "presets.json").write_text(json.dumps(report, indent=1))
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
