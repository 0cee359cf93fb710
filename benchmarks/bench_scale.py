"""Maps of thousands of keyframes: disk, build time, open time, memory, per-stage query time and
recall as the map grows, on a procedural city.

The city: streets of the project's procedural world (`dran_lightning.world.scene.street`, seeds
from 5,000,000 on, none of which training draws), ``--street-keyframes`` reference views each,
1.5 m apart, at ``--image-size`` (320x240), laid out on a grid 150 m x 100 m apart (no street sees
another). Each street's COLMAP map comes from `world.sfm.build_reconstruction` with a corner
budget of ``--max-corners`` at a relative corner quality of ``--quality-level`` (over 1,000
observations per keyframe in the database at the defaults); a map of N
keyframes is the first N keyframes of the streets in order, so every map contains the smaller
ones. The queries (``--queries``, two thirds day and one third night, made by
`export_scene`'s rules: off the path by `QueryPerturbation()`, a random appearance of the
condition) lie on the streets of the smallest map, the same queries at every size: the larger
maps only add streets.

Per size, in fresh processes (so that memory and times are the localization's own): the map
database is built once (its seconds per keyframe are recorded beside it and reused while the file
stays valid), then opened (``open_s``: ``Localizer.load_map`` of the built file) and every query
is localized twice, first with an empty keyframe cache (``cold``: the records are read from the
file, which the OS may still hold in its page cache), then again (``warm``: its keyframes in the
database's LRU). Stage seconds come from ``QueryResult.timings``; keyframe reads are timed around
``MapDatabase.keyframe`` and taken out of matching, where they happen (the refinement uses the
re-ranked keyframes, already read). ``peak_rss_mb`` is the localizing process's peak resident
memory (``VmHWM``). ``far`` is the share of queries whose re-ranked candidates all lie more than
10 m from the query. ``wrong_refined`` and ``wrong_reliable`` name the queries whose pose is
``refined``, or flagged reliable, and not within (5 m, 10 deg) of the truth (the details JSON
lists them; the table counts them). The details JSON also keeps, per query, its status, the
distance of its nearest re-ranked candidate and its stage seconds, cold and warm. Every size is
localized ``--rounds`` times, the sizes in turn, and each query's seconds are those of its fastest
round: on a shared host one run's mean moves by up to 30 % from one run to the next, the same
queries on the same map (`fastest_round`). ``full_width`` builds a database of
``--full-width-keyframes`` with a random-weight ``DRANNet(width=1.0)`` and reports its bytes per
point observation.

Generated streets, queries and maps are cached under ``--cache`` (default
``outputs/bench_scale``) and reused by later runs.

    python benchmarks/bench_scale.py [--sizes 100,1000,5000] [--queries 60] [--json FILE]
        [--database-option storage=compact] [--localizer-option whitening=pca] [--processes 2]
"""

from __future__ import annotations

import argparse
import filecmp
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STREET_SEED = 5_000_000
SPACING = 1.5  # metres between consecutive keyframes of a street
GRID = (10, 150.0, 100.0)  # streets per row, x and y distance between streets (metres)
FAR = 10.0  # metres: a candidate farther than this from the query does not see its place
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
#: ``QueryResult.timings`` keys (a failed query has none: zeros) and the keyframe reads
STAGES = ("image", "network", "retrieval", "reads", "matching", "pnp", "refinement", "total")
#: Each query is localized with an empty keyframe cache, then again with its keyframes cached.
RUNS = ("cold", "warm")


@dataclass(frozen=True)
class City:
    """What the generated world depends on (its cache key)."""

    image_size: tuple[int, int] = (320, 240)
    street_keyframes: int = 50
    max_corners: int = 3000
    quality_level: float = 0.005
    fov_deg: float = 60.0

    def key(self) -> str:
        w, h = self.image_size
        return (
            f"city-{w}x{h}-k{self.street_keyframes}-c{self.max_corners}-"
            f"q{self.quality_level:g}-f{self.fov_deg:g}"
        )


def street_offset(index: int) -> np.ndarray:
    """World position (3,) of street ``index``'s origin on the city grid."""
    per_row, dx, dy = GRID
    return np.array([(index % per_row) * dx, (index // per_row) * dy, 0.0])


def city_from_street(T_cam_from_street: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """World-to-camera (4, 4) in the city frame of a camera given in its street's frame."""
    street_from_city = np.eye(4)
    street_from_city[:3, 3] = -offset
    return T_cam_from_street @ street_from_city


def street_scene(city: City, index: int):
    from dran_lightning.world.scene import street

    return street(STREET_SEED + index, length=city.street_keyframes * SPACING)


def render_street(city: City, index: int, root: Path) -> Path:
    """Render street ``index``'s keyframes to ``root/images/db/sNNNN/`` and write its COLMAP map
    (city frame, image names relative to ``root/images``) to ``root/streets/sNNNN``; cached."""
    import pycolmap

    from dran_lightning.io.images import write_image
    from dran_lightning.world import MapOptions, build_reconstruction
    from dran_lightning.world.render import pinhole_K, render
    from dran_lightning.world.trajectory import db_arc_positions, db_pose

    out = root / "streets" / f"s{index:04d}"
    if (out / "done").is_file():
        return out
    world, (width, height) = street_scene(city, index), city.image_size
    K = pinhole_K(width, height, city.fov_deg)
    seed = STREET_SEED + index
    views, names = [], []
    for i, s in enumerate(db_arc_positions(world, city.street_keyframes, SPACING)):
        view = render(world, db_pose(world, i, s), K, city.image_size, "day", seed + i)
        names.append(f"db/s{index:04d}/{i:04d}.png")
        write_image(root / "images" / names[-1], view.image)
        views.append(view)
    options = MapOptions(max_corners=city.max_corners, quality_level=city.quality_level)
    rec = build_reconstruction(views, names, options, seed)
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(), street_offset(index)))
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    (out / "done").write_text("")
    return out


def merged_map(streets: list[Path], num_keyframes: int, out: Path) -> Path:
    """One COLMAP model (one camera) of the first ``num_keyframes`` images of the street models
    in order, with the points they observe (tracks cut to those images); cached at ``out``."""
    import pycolmap

    if (out / "done").is_file():
        return out
    merged = pycolmap.Reconstruction()
    camera_added, image_id = False, 0
    for folder in streets:
        if image_id == num_keyframes:
            break
        rec = pycolmap.Reconstruction(str(folder))
        if not camera_added:
            merged.add_camera_with_trivial_rig(rec.cameras[1])
            camera_added = True
        new_id = {}
        for old_id in sorted(rec.images):
            if image_id == num_keyframes:
                break
            old = rec.images[old_id]
            image_id += 1
            new_id[old_id] = image_id
            xy = np.array([p.xy for p in old.points2D]).reshape(-1, 2)
            image = pycolmap.Image(name=old.name, keypoints=xy, camera_id=1, image_id=image_id)
            merged.add_image_with_trivial_frame(image, old.cam_from_world())
        for point in rec.points3D.values():
            elements = [
                pycolmap.TrackElement(new_id[e.image_id], e.point2D_idx)
                for e in point.track.elements
                if e.image_id in new_id
            ]
            if not elements:
                continue
            track = pycolmap.Track()
            track.add_elements(elements)
            merged.add_point3D(point.xyz, track, point.color)
    if image_id < num_keyframes:
        raise ValueError(f"the streets hold {image_id} keyframes, fewer than {num_keyframes}")
    out.mkdir(parents=True, exist_ok=True)
    merged.write(str(out))
    (out / "done").write_text("")
    return out


def render_queries(city: City, num_streets: int, num_queries: int, root: Path) -> Path:
    """``num_queries`` queries (the first two thirds day, the rest night) spread over streets
    ``0 .. num_streets - 1`` by `export_scene`'s rules; writes ``queries_with_intrinsics.txt``
    and ``gt_poses.txt`` (city frame) to the returned folder; cached."""
    from dran_lightning.geometry import Camera
    from dran_lightning.io.images import write_image
    from dran_lightning.io.lists import QueryEntry, write_poses, write_query_list
    from dran_lightning.world import QueryPerturbation, appearance, query_pose
    from dran_lightning.world.export import rotation_to_quaternion
    from dran_lightning.world.render import pinhole_K, render

    out = root / f"queries-{num_streets}x{num_queries}"
    if (out / "done").is_file():
        return out
    width, height = city.image_size
    K = pinhole_K(width, height, city.fov_deg)
    *_, params = Camera.from_K(K, width, height, (0.0,) * 4, "PINHOLE").colmap_params()
    span = (city.street_keyframes - 1) * SPACING
    scenes = [street_scene(city, s) for s in range(num_streets)]
    num_day = math.ceil(2 * num_queries / 3)
    entries, poses = [], {}
    for q in range(num_queries):
        condition = "day" if q < num_day else "night"
        name = f"{out.name}/{condition}/{q:04d}.png"  # one folder per query set
        index = q % num_streets
        rng = np.random.default_rng([STREET_SEED, index, q])
        T = query_pose(scenes[index], rng.uniform(0.0, span), rng, QueryPerturbation())
        look = appearance(condition, rng)
        view = render(scenes[index], T, K, city.image_size, look, int(rng.integers(2**31)))
        write_image(root / "images" / name, view.image)
        T = city_from_street(T, street_offset(index))
        entries.append(QueryEntry(name, "PINHOLE", width, height, tuple(params)))
        poses[name] = (rotation_to_quaternion(T[:3, :3]), T[:3, 3])
    out.mkdir(parents=True, exist_ok=True)
    write_query_list(out / "queries_with_intrinsics.txt", entries)
    write_poses(out / "gt_poses.txt", poses)
    (out / "done").write_text("")
    return out


def generate(city: City, sizes: list[int], num_queries: int, cache: Path, extra: int = 0) -> dict:
    """The city's streets, one merged map per size (and of ``extra`` keyframes) and the queries
    (on the smallest map's streets): ``{"images", "queries", "maps": {size: sfm folder}}``."""
    root = cache / city.key()
    num_streets = math.ceil(max([*sizes, extra]) / city.street_keyframes)
    tic = time.perf_counter()
    streets = [render_street(city, s, root) for s in range(num_streets)]
    maps = {n: merged_map(streets, n, root / "maps" / f"k{n}") for n in {*sizes, extra} if n}
    query_streets = math.ceil(min(sizes) / city.street_keyframes)
    queries = render_queries(city, query_streets, num_queries, root)
    print(f"city {city.key()}: {num_streets} streets, maps and queries ready in "
          f"{time.perf_counter() - tic:.0f} s under {root}", flush=True)  # fmt: skip
    return {"images": root / "images", "queries": queries, "maps": maps}


# ---- workers: each runs in its own process (``--worker``), reads a spec, writes a JSON ----


def _options(pairs: list[str]) -> dict:
    """``key=value`` pairs as a dict, values parsed as JSON where they parse (numbers, true,
    null), else kept as strings."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"expected key=value, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _localizer(spec: dict):
    import torch

    from dran_lightning.localization import Localizer

    torch.set_num_threads(spec["threads"])
    options = {**spec["localizer_options"], **spec["database_options"]}
    if spec["full_width"]:
        from dran_lightning.localization.database import DatabaseOptions
        from dran_lightning.localization.options import LocalizerOptions
        from dran_lightning.models import DRAN

        torch.manual_seed(0)
        database = {f.name for f in fields(DatabaseOptions)}
        local = LocalizerOptions(**{k: v for k, v in options.items() if k not in database})
        extra = {k: v for k, v in options.items() if k in database}
        return Localizer(DRAN(width=1.0), local, "cpu", None, extra)
    return Localizer.from_checkpoint(spec["checkpoint"], device="cpu", **options)


def _observations(database) -> int:
    return sum(len(database.keyframe_points(i)) for i in range(len(database)))


def build_worker(spec: dict) -> dict:
    """Build (or open) the database; its build seconds are recorded beside it when it was
    written by this call, and read from there otherwise."""
    localizer = _localizer(spec)
    path, record = Path(spec["database"]), Path(spec["database"] + ".build.json")
    before = path.stat().st_mtime_ns if path.is_file() else None
    tic = time.perf_counter()
    database = localizer.load_map(spec["sfm"], spec["images"], path, progress=False)
    seconds = time.perf_counter() - tic
    if before is None or path.stat().st_mtime_ns != before or not record.is_file():
        record.write_text(json.dumps({"build_s": seconds, "mtime": path.stat().st_mtime_ns}))
    built = json.loads(record.read_text())
    if built["mtime"] != path.stat().st_mtime_ns:
        raise RuntimeError(f"{record} does not describe {path}: rebuild with --rebuild")
    return {
        "keyframes": len(database),
        "observations": _observations(database),
        "bytes": path.stat().st_size,
        "build_s": built["build_s"],
    }


def _peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def localize_worker(spec: dict) -> dict:
    """Open the built database and localize every query cold, then warm (module docstring)."""
    import torch

    from dran_lightning.geometry import Pose
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import QueryStatus, evaluate_poses

    localizer = _localizer(spec)
    tic = time.perf_counter()
    database = localizer.load_map(spec["sfm"], spec["images"], spec["database"], progress=False)
    open_s = time.perf_counter() - tic
    reads = [0.0]
    read_keyframe = database.keyframe

    def timed_keyframe(index: int):
        start = time.perf_counter()
        try:
            return read_keyframe(index)
        finally:
            reads[0] += time.perf_counter() - start

    database.keyframe = timed_keyframe
    centres = database.poses.inv().t.to(torch.float64)
    index = {name: i for i, name in enumerate(database.names)}
    entries = read_query_list(Path(spec["queries"]) / "queries_with_intrinsics.txt")
    gt = read_poses(Path(spec["queries"]) / "gt_poses.txt")
    estimates, far, statuses, trusted, per_query = {}, 0, {}, {}, []
    for entry in entries:
        seconds = {}
        for run in RUNS:
            if run == "cold":
                database._cache.clear()
            reads[0] = 0.0
            (result,) = localizer.localize_list([entry], spec["images"])
            timings = dict(result.timings)
            timings["reads"] = reads[0]
            timings["matching"] = max(0.0, timings.get("matching", 0.0) - reads[0])
            seconds[run] = {k: round(timings.get(k, 0.0), 4) for k in STAGES}
        if result.q_from_world is not None:
            estimates[entry.name] = result.colmap_pose()
        statuses[str(result.status)] = statuses.get(str(result.status), 0) + 1
        trusted[entry.name] = (result.status is QueryStatus.REFINED, bool(result.reliable))
        qvec, tvec = gt[entry.name]
        q_from_world = Pose.from_colmap(torch.tensor(qvec), torch.tensor(tvec))
        centre = q_from_world.inv().t.to(torch.float64)
        names = [name for name, _ in result.candidates] or list(result.retrieved)
        distances = [float(torch.linalg.vector_norm(centres[index[n]] - centre)) for n in names]
        far += bool(distances) and min(distances) > FAR
        nearest = round(min(distances), 2) if distances else None
        per_query.append(
            {
                "name": entry.name,
                "status": str(result.status),
                "nearest_candidate_m": nearest,
                **seconds,
            }
        )
    evaluation = evaluate_poses(gt, estimates, THRESHOLDS)
    day_night = {
        condition: [round(100 * r, 1) for r in stats.recall]
        for condition, stats in evaluation.stats.items()
    }
    return {
        "open_s": open_s,
        "peak_rss_mb": _peak_rss_mb(),
        "recall": [round(100 * r, 1) for r in evaluation.stats["all"].recall],
        "recall_by_condition": day_night,
        "far_share": far / len(entries),
        "statuses": statuses,
        **wrong_poses(evaluation.errors, trusted),
        "queries": len(entries),
        "per_query": per_query,
    }


def fastest_round(rounds: list[dict]) -> dict:
    """One size's localizations of ``--rounds`` rounds as one: each query's stage seconds (cold
    and warm apart) from the round where its total was least, their means, the least open time
    and the largest peak memory; the rest (recall, statuses) from the first round, with
    ``rounds_agree`` saying whether every round gave the same statuses and recall."""
    first = rounds[0]
    per_query = []
    for i, query in enumerate(first["per_query"]):
        runs = [r["per_query"][i] for r in rounds]
        best = {run: min((q[run] for q in runs), key=lambda t: t["total"]) for run in RUNS}
        per_query.append({**query, **best})
    agree = all(
        r["recall"] == first["recall"] and r["statuses"] == first["statuses"] for r in rounds
    )
    return {
        **first,
        "open_s": min(r["open_s"] for r in rounds),
        "peak_rss_mb": max(r["peak_rss_mb"] for r in rounds),
        "stages": {
            run: {k: float(np.mean([q[run][k] for q in per_query])) for k in STAGES} for run in RUNS
        },
        "per_query": per_query,
        "rounds": len(rounds),
        "rounds_agree": agree,
        "query_s_warm_by_round": [
            round(float(np.mean([q["warm"]["total"] for q in r["per_query"]])), 4) for r in rounds
        ],
    }


def wrong_poses(
    errors: dict[str, tuple[float, float]], trusted: dict[str, tuple[bool, bool]]
) -> dict[str, list[str]]:
    """The queries whose pose a user would trust and should not: ``wrong_refined`` (status
    ``refined``) and ``wrong_reliable`` (flagged reliable), outside the loosest threshold.

    Args:
        errors: per query name, its translation and rotation (degrees) errors.
        trusted: per query name, (refined, reliable).
    """
    t_max, R_max = THRESHOLDS[-1]
    wrong = sorted(n for n, (t, R) in errors.items() if not (t <= t_max and R <= R_max))
    return {
        "wrong_refined": [n for n in wrong if trusted[n][0]],
        "wrong_reliable": [n for n in wrong if trusted[n][1]],
    }


WORKERS = {"build": build_worker, "localize": localize_worker}


def run_worker(kind: str, spec: dict, in_process: bool) -> dict:
    """``WORKERS[kind](spec)`` in a fresh Python process (in this one with ``in_process``)."""
    if in_process:
        return WORKERS[kind](spec)
    out = Path(spec["database"] + f".{kind}-worker{os.getpid()}.json")
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--worker",
        kind,
        json.dumps(spec),
        str(out),
    ]
    subprocess.run(command, check=True)
    try:
        return json.loads(out.read_text())
    finally:
        out.unlink()


def multi_process_build(spec: dict, processes: int) -> dict:
    """A fresh build of the map database by ``processes`` ranks, as a user runs it: ``dran
    predict --config localize_predict.yaml`` with ``trainer.devices`` ``processes``, DDP over
    gloo, one thread per rank, on a list of the first ``processes`` queries (one per rank; each
    rank builds its share of the keyframes, rank 0 merges them:
    ``LocalizationPredictModule.setup``). Returns the command's wall seconds (start-up and the
    queries included) and whether its file is the one-process database byte for byte; the file
    is then deleted."""
    from dran_lightning.io.lists import read_query_list, write_query_list

    folder = Path(spec["database"] + f".{processes}proc")
    folder.mkdir(exist_ok=True)
    database = folder / "database.h5"
    database.unlink(missing_ok=True)
    entries = read_query_list(Path(spec["queries"]) / "queries_with_intrinsics.txt")
    write_query_list(folder / "queries.txt", entries[:processes])
    options = [
        f"--model.init_args.{group}.{key}={json.dumps(value)}"
        for group, key_values in (
            ("options", spec["localizer_options"]),
            ("database_options", spec["database_options"]),
        )
        for key, value in key_values.items()
    ]
    if spec["checkpoint"]:
        options.append(f"--model.init_args.checkpoint={spec['checkpoint']}")
    command = [
        str(Path(sys.executable).with_name("dran")), "predict",
        "--config", "localize_predict.yaml", "--trainer.accelerator=cpu",
        f"--trainer.devices={processes}", "--trainer.strategy=ddp",
        f"--trainer.default_root_dir={folder}",
        f"--trainer.callbacks.init_args.output={folder}/poses.txt",
        f"--model.init_args.sfm={spec['sfm']}", f"--model.init_args.images={spec['images']}",
        f"--model.init_args.database={database}", f"--data.init_args.queries={folder}/queries.txt",
        f"--data.init_args.images={spec['images']}", *options,
    ]  # fmt: skip
    tic = time.perf_counter()
    subprocess.run(command, check=True, cwd=folder, env={**os.environ, "OMP_NUM_THREADS": "1"})
    seconds = time.perf_counter() - tic
    identical = filecmp.cmp(database, spec["database"], shallow=False)
    database.unlink()
    return {"seconds": seconds, "identical": identical}


# ---- the benchmark ----


def database_path(cache: Path, city: City, label: str, options: dict) -> str:
    key = "-".join(f"{k}={v}" for k, v in sorted(options.items())) or "default"
    folder = cache / city.key() / "databases"
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder / f"{label}-{key}.h5")


def run(args: argparse.Namespace) -> dict:
    city = City(tuple(args.image_size), args.street_keyframes, args.max_corners, args.quality_level)
    sizes = sorted(int(s) for s in args.sizes.split(","))
    full = args.full_width_keyframes
    data = generate(city, sizes, args.queries, args.cache, full)
    database_options = _options(args.database_option)
    base = {
        "images": str(data["images"]),
        "queries": str(data["queries"]),
        "localizer_options": _options(args.localizer_option),
        "database_options": database_options,
        "checkpoint": args.checkpoint,
        "threads": args.threads,
        "full_width": False,
    }
    report = {"sizes": []}
    details = []
    if full:
        spec = {**base, "full_width": True, "sfm": str(data["maps"][full])}
        spec["localizer_options"] = {}
        spec["database"] = database_path(args.cache, city, f"fullwidth-k{full}", database_options)
        built = run_worker("build", spec, args.in_process)
        report["full_width"] = {
            "keyframes": built["keyframes"],
            "bytes_per_observation": round(built["bytes"] / built["observations"], 1),
        }
        per = built["bytes"] / built["observations"]
        print(f"full width (random DRANNet(width=1.0)): {built['keyframes']} keyframes, "
              f"{built['observations']} observations, {per:.0f} B each", flush=True)  # fmt: skip
    specs, built, two = {}, {}, {}
    for n in sizes:
        spec = {**base, "sfm": str(data["maps"][n])}
        label = f"k{n}" + ("" if args.checkpoint is None else f"-{Path(args.checkpoint).stem}")
        spec["database"] = database_path(args.cache, city, label, database_options)
        specs[n] = spec
        built[n] = run_worker("build", spec, args.in_process)
        two[n] = multi_process_build(spec, args.processes) if args.processes > 1 else None
    rounds = {n: [] for n in sizes}
    for r in range(args.rounds):
        for n in sizes:
            rounds[n].append(run_worker("localize", specs[n], args.in_process))
            print(f"size {n}: round {r + 1} of {args.rounds} done", flush=True)
    for n in sizes:
        local, b = fastest_round(rounds[n]), built[n]
        row = {
            "keyframes": b["keyframes"],
            "observations": b["observations"],
            "bytes_per_observation": round(b["bytes"] / b["observations"], 1),
            "build_s_per_keyframe": round(b["build_s"] / b["keyframes"], 4),
            "open_s": round(local["open_s"], 3),
            "query_s_warm": round(local["stages"]["warm"]["total"], 4),
            "query_s_cold": round(local["stages"]["cold"]["total"], 4),
            "peak_rss_mb": round(local["peak_rss_mb"], 1),
            "recall": local["recall"],
        }
        if two[n] is not None:
            row["build_s_per_keyframe_2proc"] = round(two[n]["seconds"] / b["keyframes"], 4)
            row["build_2proc_identical"] = two[n]["identical"]
        report["sizes"].append(row)
        details.append({**row, "bytes": b["bytes"], **local})
    report.setdefault("full_width", None)
    return report, details


def table(report: dict, details: list[dict], processes: int) -> str:
    lines = [
        "keyframes  obs/kf  B/obs   total GB  build s/kf  2-proc s/kf  open s  peak RSS MB  "
        "far>10m  recall % (0.25m,2d / 0.5m,5d / 5m,10d)  day | night (0.25m,2d)  "
        "wrong refined | reliable"
    ]
    for d in details:
        two = d.get("build_s_per_keyframe_2proc")
        two = "-" if two is None else f"{two:.3f}" + ("" if d["build_2proc_identical"] else "!")
        cond = d["recall_by_condition"]
        lines.append(
            f"{d['keyframes']:9d}  {d['observations'] / d['keyframes']:6.0f}  "
            f"{d['bytes_per_observation']:6.0f}  {d['bytes'] / 1e9:8.2f}  "
            f"{d['build_s_per_keyframe']:10.3f}  {two:>11}  {d['open_s']:6.2f}  "
            f"{d['peak_rss_mb']:11.0f}  {100 * d['far_share']:6.1f}%  "
            f"{' / '.join(f'{r:.1f}' for r in d['recall']):>37}  "
            f"{_condition(cond, 'day'):.1f} | {_condition(cond, 'night'):.1f}  "
            f"{len(d['wrong_refined']):13d} | {len(d['wrong_reliable'])}"
        )
    lines.append("")
    lines.append("per-query seconds by stage (mean), cold | warm keyframe cache:")
    lines.append("keyframes  " + "  ".join(f"{s:>17}" for s in STAGES))
    for d in details:
        cold, warm = d["stages"]["cold"], d["stages"]["warm"]
        cells = [f"{cold[s]:8.4f}|{warm[s]:8.4f}" for s in STAGES]
        lines.append(f"{d['keyframes']:9d}  " + "  ".join(cells))
    if processes > 1:
        lines.append(
            f"{processes}-proc: dran predict over {processes} DDP ranks (gloo, one thread each), "
            "wall seconds with start-up and one query per rank, per keyframe; '!' marks a "
            "database that differs from the one-process file, which is expected when the "
            "one-process build ran another number of threads (oneDNN's convolutions round "
            "differently); at one thread per process the files are the same"
        )
    base = details[0]
    for d in details[1:]:
        seconds = d["stages"]["warm"]["total"] / base["stages"]["warm"]["total"]
        lines.append(
            f"{d['keyframes']} against {base['keyframes']} keyframes, the same run: per-query "
            f"seconds (warm) x{seconds:.2f}, "
            f"peak memory x{d['peak_rss_mb'] / base['peak_rss_mb']:.2f}, recall at "
            f"(0.25 m, 2 deg) {d['recall'][0] - base['recall'][0]:+.1f} points"
        )
    fw = report.get("full_width")
    if fw:
        lines.append(
            f"full width: {fw['keyframes']} keyframes, {fw['bytes_per_observation']:.0f} B per "
            "observation"
        )
    return "\n".join(lines)


def _condition(recall_by_condition: dict, condition: str) -> float:
    """The tightest recall of the queries of ``condition`` (their folder ``<set>/<condition>``)."""
    for key, recall in recall_by_condition.items():
        if key.endswith(f"/{condition}"):
            return recall[0]
    return 0.0


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000,5000", help="map sizes in keyframes")
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--json", type=Path, help="write the report here")
    parser.add_argument("--cache", type=Path, default=ROOT / "outputs" / "bench_scale")
    parser.add_argument("--image-size", type=int, nargs=2, default=(320, 240))
    parser.add_argument("--street-keyframes", type=int, default=50)
    parser.add_argument("--max-corners", type=int, default=City.max_corners)
    parser.add_argument("--quality-level", type=float, default=City.quality_level,
                        help="the corner detector's relative quality threshold")  # fmt: skip
    parser.add_argument("--full-width-keyframes", type=int, default=100,
                        help="keyframes of the full-width database (0: skip it)")  # fmt: skip
    parser.add_argument("--checkpoint", default=None, help="default: the embedded weights")
    parser.add_argument("--database-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a DatabaseOptions field, e.g. storage=compact")  # fmt: skip
    parser.add_argument("--localizer-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a LocalizerOptions field, e.g. whitening=pca")  # fmt: skip
    parser.add_argument("--processes", type=int, default=2,
                        help="also time a build by this many processes (1: skip)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--rounds", type=int, default=3,
                        help="localize every size this many times, the sizes in turn; "
                        "each query's seconds are its fastest round's")  # fmt: skip
    parser.add_argument("--in-process", action="store_true",
                        help="run the builds and localizations in this process (for tests: "
                        "peak memory is then the whole run's)")  # fmt: skip
    parser.add_argument(
        "--worker", nargs=3, metavar=("KIND", "SPEC", "OUT"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    if args.worker:
        kind, spec, out = args.worker
        Path(out).write_text(json.dumps(WORKERS[kind](json.loads(spec))))
        return 0
    tic = time.perf_counter()
    report, details = run(args)
    print(f"\n{cpu_name()}, {args.threads} threads, {args.queries} queries, "
          f"{time.perf_counter() - tic:.0f} s in all")  # fmt: skip
    print(table(report, details, args.processes))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
        args.json.with_suffix(".details.json").write_text(json.dumps(details, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
