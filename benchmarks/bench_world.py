"""Speed of the procedural world: frames per second of `render` at 640x480 per condition and scene
(and with 2x2 supersampling), the ray-casting stage against a brute-force baseline (every quad
against every pixel, measured in the same run, checked to give the same depth), the photo textures
(`world.photos`, every surface photo-textured, with the real-camera effects) against the
procedural textures of the same views in the same run, the one-off build of the photo bank, and
the time of a small `export_scene`.

    .venv/bin/python benchmarks/bench_world.py [--quick] [--size 640 480] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from dran_lightning.world import (
    export_scene,
    make_scene,
    pinhole_K,
    raycast,
    render,
)
from dran_lightning.world.appearance import appearance, photographic
from dran_lightning.world.photos import assign_photos, photo_bank
from dran_lightning.world.trajectory import db_arc_positions, db_pose


def raycast_brute_force(scene, cam_from_world, K, size):
    """Baseline: intersect all rays with all front-facing quads (no screen-space bounds)."""
    width, height = size
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    ys, xs = np.mgrid[0:height, 0:width]
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(xs.shape)], -1)
    depth = np.full((height, width), np.inf)
    origins = scene.origins @ R.T + t
    normals, us, vs = scene.normals @ R.T, scene.u @ R.T, scene.v @ R.T
    for m in range(scene.num_quads):
        offset = normals[m] @ origins[m]
        if offset >= 0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            z = offset / (d @ normals[m])
        p = d * z[..., None] - origins[m]
        a, b = p @ us[m], p @ vs[m]
        la, lb = scene.sizes[m]
        hit = (z > 0.05) & (z < depth) & (a >= 0) & (a <= la) & (b >= 0) & (b <= lb)
        depth[hit] = z[hit]
    depth[~np.isfinite(depth)] = 0.0
    return depth


def db_poses(scene, num_views):
    """World-to-camera (4, 4) of ``num_views`` database views 3 m apart along the path."""
    return [db_pose(scene, i, s) for i, s in enumerate(db_arc_positions(scene, num_views, 3.0))]


def best_of(repeats, fn):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer views and repeats, one scene")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    size, repeats = tuple(args.size), 1 if args.quick else args.repeats
    K = pinhole_K(*size)
    scenes = ("street",) if args.quick else ("street", "room", "courtyard")
    conditions = ("day", "night") if args.quick else ("day", "night", "winter", "underexposed")
    num_views = 2 if args.quick else 4
    print(f"render {size[0]}x{size[1]}, best of {repeats}, {num_views} views per scene")
    for kind in scenes:
        scene = make_scene(kind, seed=0)
        poses = db_poses(scene, num_views)
        t_fast = t_brute = 0.0
        for T in poses:
            dt, hits = best_of(repeats, lambda T=T, scene=scene: raycast(scene, T, K, size))
            db, depth = best_of(1, lambda T=T, scene=scene: raycast_brute_force(scene, T, K, size))
            same = np.isclose(hits.depth, depth, rtol=1e-3, atol=1e-4).mean()
            assert same > 0.999, f"raycast differs from the brute force on {1 - same:.2%} pixels"
            t_fast, t_brute = t_fast + dt, t_brute + db
        print(
            f"  {kind:9s} ({scene.num_quads} quads) raycast {1e3 * t_fast / num_views:6.1f} ms/view"
            f" vs brute force {1e3 * t_brute / num_views:7.1f} ms: {t_brute / t_fast:5.1f}x faster"
        )
        for condition in conditions:
            total = sum(
                best_of(repeats, lambda T=T, sc=scene, c=condition: render(sc, T, K, size, c))[0]
                for T in poses
            )
            print(
                f"  {kind:9s} {condition:12s} {num_views / total:5.2f} frames/s"
                f" ({1e3 * total / num_views:6.1f} ms/frame)"
            )
    start = time.perf_counter()
    bank = photo_bank()
    print(f"photo bank: {bank.num_tiles} tiles built in {time.perf_counter() - start:.2f} s (once)")
    for kind in scenes:
        scene = make_scene(kind, seed=0)
        textured = assign_photos(scene, bank, fraction=1.0)
        poses = db_poses(scene, num_views)
        for condition in ("day", "night"):
            rng = np.random.default_rng(0)
            camera = photographic(appearance(condition), rng)
            t_plain = t_photo = 0.0
            for T in poses:
                t_plain += best_of(
                    repeats, lambda T=T, sc=scene, c=condition: render(sc, T, K, size, c)
                )[0]
                t_photo += best_of(
                    repeats, lambda T=T, sc=textured, c=camera: render(sc, T, K, size, c)
                )[0]
            print(
                f"  {kind:9s} {condition:5s} photos + camera effects {num_views / t_photo:5.2f}"
                f" frames/s vs procedural {num_views / t_plain:5.2f}: {t_plain / t_photo:4.2f}x"
            )
    scene = make_scene("street", seed=0)
    T = db_pose(scene, 0, 3.0)
    for s in (1, 2):
        dt = best_of(repeats, lambda s=s: render(scene, T, K, size, "day", supersample=s))[0]
        print(f"  street day supersample={s}: {1 / dt:5.2f} frames/s ({1e3 * dt:6.1f} ms/frame)")
    with tempfile.TemporaryDirectory() as root:
        start = time.perf_counter()
        paths = export_scene(root, num_db=12, queries_per_condition=3, image_size=(320, 240))
        elapsed = time.perf_counter() - start
    print(f"export_scene 12 db + {len(paths.query_names)} queries at 320x240: {elapsed:.2f} s")


if __name__ == "__main__":
    main()
