"""Refinement from prior poses, against the full pipeline measured in the same run.

Two parts, with the embedded weights on the procedural street of ``dran demo``:

1. ``--prior-poses``: the benchmark's queries refined from their ground-truth poses perturbed by
   up to ``--max-offset`` metres and ``--max-angle`` degrees (uniform magnitudes, random
   directions); recall at (0.25 m, 2 deg) against the full pipeline's on the same queries.
2. Tracking: a rendered trajectory; each frame is refined from the previous frame's pose, and
   localized by the full pipeline only when that refinement is not ``refined`` (the tracking
   example of docs/usage.md §3.5); per-frame seconds and recall against the full pipeline on every
   frame.

The header names the CPU, torch's capability and the dispatch (``dran_lightning.hardware``), then
the compute paths the localizer runs, as ``dran localize``'s summary does.

    python benchmarks/bench_tracking.py [--quick] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def perturb(pose, max_offset: float, max_angle: float, rng: np.random.Generator):
    """``pose`` (world-to-camera) with its camera moved by up to ``max_offset`` and turned by up
    to ``max_angle`` degrees, in uniformly random directions."""
    from dran_lightning.geometry import Pose

    def direction() -> np.ndarray:
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    offset = direction() * rng.uniform(0, max_offset)
    axis = direction() * np.radians(rng.uniform(0, max_angle))
    turn = Pose.from_aa(torch.from_numpy(axis), torch.zeros(3, dtype=torch.float64))
    world_from_cam = pose.inv()
    moved = Pose(world_from_cam.R, world_from_cam.t + torch.from_numpy(offset))
    return turn @ moved.inv()


def recall(results, gt) -> float:
    from dran_lightning.geometry import Pose

    hits = 0
    for r in results:
        if r.q_from_world is None:
            continue
        T = Pose.from_colmap(*(torch.from_numpy(x) for x in gt[r.name]))
        dR, dt = (r.q_from_world.inv() @ T).magnitude()
        hits += float(dR) < 2.0 and float(dt) < 0.25
    return hits / max(1, len(results))


def median_seconds(results) -> float:
    return float(np.median([r.timings["total"] for r in results]))


def prior_part(loc, bench, args) -> None:
    from dran_lightning.geometry import Pose
    from dran_lightning.io.lists import read_poses, read_query_list

    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    rng = np.random.default_rng(args.seed)
    priors = {
        name: perturb(Pose.from_colmap(*(torch.from_numpy(x) for x in qt)), args.max_offset,
                      args.max_angle, rng)
        for name, qt in gt.items()
    }  # fmt: skip
    full = loc.localize_list(entries, bench.images)
    refined = loc.localize_list(entries, bench.images, priors=priors)
    statuses = {s: sum(r.status == s for r in refined) for s in ("refined", "prior_only")}
    print(f"\n== prior poses (up to {args.max_offset} m, {args.max_angle} deg off), "
          f"{len(entries)} queries")  # fmt: skip
    print(f"recall (0.25 m, 2 deg): full pipeline {recall(full, gt):.1%}, from priors "
          f"{recall(refined, gt):.1%} ({statuses})")  # fmt: skip
    ratio = median_seconds(full) / median_seconds(refined)
    print(f"median s/query: full {median_seconds(full):.2f}, from priors "
          f"{median_seconds(refined):.2f} ({ratio:.1f}x)")  # fmt: skip


def trajectory(world, num: int, step: float, start: float):
    """World-to-camera poses (4, 4) along the path: a gentle lateral sway and yaw."""
    from dran_lightning.world.render import camera_pose
    from dran_lightning.world.trajectory import path_frame

    poses = []
    for k in range(num):
        point, heading = path_frame(world, start + k * step)
        side = np.radians(heading + 90.0)
        sway = 0.6 * np.sin(k / 4.0)
        point = point + sway * np.array([np.cos(side), np.sin(side), 0.0])
        poses.append(camera_pose(point, heading + 8.0 * np.sin(k / 6.0), 2.0 * np.sin(k / 5.0)))
    return poses


def tracking_part(loc, bench, args, folder: Path) -> None:
    from dran_lightning.geometry import Camera, Pose
    from dran_lightning.world import make_scene, pinhole_K, render

    world = make_scene("street", args.seed)
    width, height = args.size
    K = pinhole_K(width, height, 60.0)
    camera = Camera.from_K(K, width, height, model="PINHOLE")
    frames = []
    for k, T in enumerate(trajectory(world, args.frames, 0.25, 4.0)):
        view = render(world, T, K, (width, height), "day", 1000 + k)
        frames.append((f"frame{k:03d}", view.image, Pose.from_matrix(torch.from_numpy(T))))
    full, tracked, fallbacks = [], [], 0
    previous = None
    for name, image, _ in frames:
        full.append(loc.localize(image, camera, name))
        result = None
        if previous is not None:
            result = loc.localize(image, camera, name, prior=previous)
        if result is None or result.status != "refined":
            fallbacks += previous is not None
            result = loc.localize(image, camera, name)
        tracked.append(result)
        previous = result.q_from_world if result.status == "refined" else None
    gt = {name: tuple(x.numpy() for x in T.to_colmap()) for name, _, T in frames}
    print(f"\n== tracking: {len(frames)} frames at {width}x{height}, 0.25 m apart")
    print(
        f"recall (0.25 m, 2 deg): full pipeline {recall(full, gt):.1%}, tracking "
        f"{recall(tracked, gt):.1%} ({fallbacks} frames fell back to the full pipeline)"
    )
    per_frame = [r.timings["total"] for r in tracked[1:]]
    ratio = median_seconds(full[1:]) / float(np.median(per_frame))
    print(
        f"median s/frame: full {median_seconds(full[1:]):.2f}, tracking "
        f"{float(np.median(per_frame)):.2f} ({ratio:.1f}x; retrieval skipped)"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller map and trajectory")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-offset", type=float, default=2.0, help="metres")
    parser.add_argument("--max-angle", type=float, default=10.0, help="degrees")
    parser.add_argument("--frames", type=int, default=24)
    args = parser.parse_args(argv)
    args.size = (320, 240) if args.quick else (640, 480)
    if args.threads:
        torch.set_num_threads(args.threads)
    from dran_lightning import hardware
    from dran_lightning.commands.localize import compute_summary
    from dran_lightning.localization import Localizer
    from dran_lightning.world import export_scene

    print(f"bench_tracking: {torch.get_num_threads()} threads; {hardware.machine_summary()}")

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        tic = time.perf_counter()
        bench = export_scene(
            folder / "b", seed=args.seed, num_db=16 if args.quick else 40,
            queries_per_condition=4 if args.quick else 10, image_size=args.size,
        )  # fmt: skip
        hardware.retain_freed_memory()  # the allocator the dran command sets up
        loc = Localizer.from_checkpoint(None)  # the LM options the weights record
        loc.load_map(bench.sfm, bench.images, folder / "db.h5", progress=False)
        print(f"map: {len(loc.database)} keyframes ({time.perf_counter() - tic:.0f} s)")
        print(compute_summary(loc))
        prior_part(loc, bench, args)
        tracking_part(loc, bench, args, folder)


if __name__ == "__main__":
    main()
