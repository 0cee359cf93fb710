"""The ``reliable`` rule on the demo street: kept share and recall over the reliable queries.

Localizes the ``dran demo`` street (``export_scene(seed, num_db=40, queries_per_condition=10,
image_size=(640, 480))``, the embedded weights with the LM options they record, mode full)
for each seed, plus junk queries (noise, left-right and top-bottom mirrored versions of some
queries), and writes one record per query (``QueryResult.to_record`` with its errors) to
``--records``. The
table then re-judges the records with the default ``ReliabilityRule`` and with each of its
bounds relaxed, so that what each bound contributes shows:

    rule | per seed and condition: kept share, recall over the kept at (0.25 m, 2 deg),
         | share of the correct queries kept | junk queries kept

Usage::

    python benchmarks/bench_confidence.py --records /tmp/confidence.jsonl   # localize + table
    python benchmarks/bench_confidence.py --records /tmp/confidence.jsonl --table-only
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

THRESHOLD = (0.25, 2.0)
JUNK_PER_SEED = 4  # queries whose junk versions are localized, per seed


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--records", type=Path, required=True, help="JSON lines, one per query")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--table-only", action="store_true", help="re-judge existing records")
    return parser.parse_args()


def junk_images(image: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "noise": rng.random(image.shape).astype(np.float32),
        "mirrored": np.ascontiguousarray(image[:, ::-1]),
        "upside_down": np.ascontiguousarray(image[::-1]),
    }


def localize_seed(seed: int, out, folder: Path) -> None:
    """Localize one street's queries and junk queries, one JSON line each to ``out``."""
    from dran_lightning import hardware
    from dran_lightning.io.images import read_image
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer, evaluate_poses
    from dran_lightning.world import export_scene

    bench = export_scene(folder / f"street{seed}", seed=seed, num_db=40,
                             queries_per_condition=10, image_size=(640, 480))  # fmt: skip
    hardware.retain_freed_memory()  # the allocator the dran command sets up
    localizer = Localizer.from_checkpoint(None, mode="full")
    localizer.load_map(bench.sfm, bench.images, folder / f"database{seed}.h5")
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    rng = np.random.default_rng(seed)
    junk = [
        (entry, what, picture)
        for entry in entries[:: len(entries) // JUNK_PER_SEED][:JUNK_PER_SEED]
        for what, picture in junk_images(read_image(bench.images / entry.name), rng).items()
    ]
    for entry in tqdm(entries, desc=f"street {seed}"):
        result = localizer.localize_list([entry], bench.images)[0]
        errors = evaluate_poses({entry.name: gt[entry.name]}, _estimates(result)).errors
        record = {"seed": seed, "kind": "query", **result.to_record(),
                  "errors": errors[entry.name]}  # fmt: skip
        out.write(json.dumps(record) + "\n")
        out.flush()
    for entry, what, picture in tqdm(junk, desc=f"junk {seed}"):
        result = localizer.localize(picture, entry.camera(), f"junk/{what}/{entry.name}")
        out.write(json.dumps({"seed": seed, "kind": what, **result.to_record()}) + "\n")
        out.flush()


def _estimates(result) -> dict:
    return {} if result.q_from_world is None else {result.name: result.colmap_pose()}


def rules():
    """``(name, kept(record) -> bool)``: no rule, the status alone, the default rule and, per
    bound, the default rule with that bound relaxed."""
    from dran_lightning.localization.confidence import DEFAULT_RULE, Confidence, ReliabilityRule

    def judge(rule):
        def kept(r):
            confidence = r["confidence"] and Confidence.from_record(r["confidence"])
            return not rule.problem(r["status"], confidence)

        return kept

    relaxed = {"min_inliers": 0, "min_inlier_ratio": 0.0, "few_inliers": 0,
               "few_inliers_ratio": 0.0}  # fmt: skip
    out = [("all queries", lambda r: True), ("status refined", lambda r: r["status"] == "refined"),
           ("default rule", judge(DEFAULT_RULE))]  # fmt: skip
    for f in fields(ReliabilityRule):
        value = relaxed.get(f.name, math.inf)
        out.append((f"{f.name} off", judge(replace(DEFAULT_RULE, **{f.name: value}))))
    return out


def table(records: list[dict]) -> str:
    seeds = sorted({r["seed"] for r in records})
    groups = [(s, c) for s in seeds for c in ("day", "night")]
    head = f"{'rule':<26}" + "".join(f" {f'seed {s} {c}: kept recall of-correct':>36}"
                                     for s, c in groups) + f" {'junk kept':>10}"  # fmt: skip
    lines = [f"recall at ({THRESHOLD[0]} m, {THRESHOLD[1]} deg) over the kept queries", head]
    junk = [r for r in records if r["kind"] != "query"]
    for name, kept_fn in rules():
        row = f"{name:<26}"
        for seed, condition in groups:
            group = [r for r in records if r["seed"] == seed and r["kind"] == "query"
                     and f"/{condition}/" in f"/{r['name']}"]  # fmt: skip
            correct = np.array([r["errors"][0] <= THRESHOLD[0] and r["errors"][1] <= THRESHOLD[1]
                                for r in group])  # fmt: skip
            kept = np.array([kept_fn(r) for r in group])
            recall = correct[kept].mean() if kept.any() else math.nan
            of_correct = kept[correct].mean() if correct.any() else math.nan
            cell = f"{kept.sum()}/{len(group)} {100 * recall:5.1f}% {100 * of_correct:5.1f}%"
            row += f" {cell:>36}"
        lines.append(row + f" {f'{sum(kept_fn(r) for r in junk)}/{len(junk)}':>10}")
    return "\n".join(lines)


MEASURES = ("inlier_ratio", "num_inliers", "reprojection", "pnp_sigma_position",
            "pnp_sigma_rotation", "shift_position", "shift_rotation", "cost")  # fmt: skip


def ranges(records: list[dict]) -> str:
    """Per measure, its range over the correct queries, the wrong ones and the junk ones (those
    with a PnP pose; positions over the depth)."""

    def kind(r):
        if r["kind"] != "query":
            return "junk"
        ok = r["errors"][0] <= THRESHOLD[0] and r["errors"][1] <= THRESHOLD[1]
        return "correct" if ok else "wrong"

    groups = ("correct", "wrong", "junk")
    lines = [f"{'measure (with a PnP pose)':<26}" + "".join(f" {k:>22}" for k in groups)]
    for name in MEASURES:
        row = f"{name:<26}"
        for group in groups:
            values = [r["confidence"][name] / (r["confidence"]["depth"] if "position" in name
                                               else 1.0)
                      for r in records if kind(r) == group and r["confidence"] is not None
                      and r["confidence"]["num_inliers"] > 0]  # fmt: skip
            cell = f"{min(values):.3g} - {max(values):.3g} ({len(values)})" if values else "-"
            row += f" {cell:>22}"
        lines.append(row)
    return "\n".join(lines)


def main() -> None:
    args = parse_args()
    if not args.table_only:
        with tempfile.TemporaryDirectory() as tmp, args.records.open("w") as out:
            for seed in args.seeds:
                localize_seed(seed, out, Path(tmp))
    records = [json.loads(line) for line in args.records.read_text().splitlines() if line]
    print(table(records))
    print()
    print(ranges(records))


if __name__ == "__main__":
    main()
