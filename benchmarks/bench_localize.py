"""Per-query seconds by stage of the localization pipeline against the reference design.

Both designs localize the same queries of a procedural scene with the same network, the same
retrieved candidates, the same options (the ratio-test factor the reference's Aachen and CMU
configurations use, 0.12, unless ``--ratio-factor``), the same PnP and the same LM, so they must
give the same PnP poses, and the same refined poses where ours accepts the refinement (checked):

- ours: the map database cache (built once, not timed per query; the exact float32 storage unless
  ``--storage compact``: the compact storage's int8 samples move some matches, and so the poses,
  away from the reference design's), one channels-last forward pass
  per query, all candidates matched in one batched product with the counting ratio test, the
  candidates' PnP on parallel threads;
- reference design (docs/reference.md §9): no cache: the query and each of the N candidates go
  through the network (in PyTorch's default layout, as the reference) for every query, hypercolumns
  and features are sampled at the points on the fly, one correlation per candidate, and the ratio
  test of every point in a Python loop (topk + item).

Each (design, setting, size, screen) runs in its own process so that the peak memory
(ru_maxrss) is its own, after one untimed query (``--warmup``: first-call costs); the reference
design's with the C library's default allocator (``DRAN_ALLOCATOR=system``, as the reference code
runs), ours with what the dran command sets up (``hardware.retain_freed_memory``; run the whole
benchmark under ``DRAN_ALLOCATOR=system`` to time ours without it). The header
names the CPU, torch's CPU capability and the dispatch (``dran_lightning.hardware``); every row
of ours names the matching path it ran. ``--screens`` forces the float32 correlation's screen
each way (``none`` is the plain float32 product), so that a run shows that no path is slower
than the plain product on this machine. The bfloat16 row runs only where bf16 is native
(``DRAN_BF16=1`` forces it). Usage::

    python benchmarks/bench_localize.py            # 1024x768 and 640x480, full and light
    python benchmarks/bench_localize.py --quick    # 640x480, full only, 1 query
    python benchmarks/bench_localize.py --sizes 1024x768 --settings full \
        --screens auto none subspace bfloat16       # the dispatch forced each way
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 python benchmarks/bench_localize.py
                                                   # computes as an AVX2-only CPU (simulation)
    python benchmarks/bench_localize.py --device cuda --threads 16   # both designs on a GPU
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dran_lightning import hardware
from dran_lightning.localization.matching import SCREENS
from dran_lightning.localization.options import PRESETS

#: The ratio-test factor of the reference's Aachen and CMU configurations (its RobotCar one is
#: 0.006): its per-point top-k then takes k = 12 % of the cells.
REFERENCE_RATIO_FACTOR = PRESETS["reference"]["ratio_factor"]

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
#: Environment variables that make a CPU compute as a lesser one (torch, oneDNN, MKL).
ISA_VARIABLES = (
    "ATEN_CPU_CAPABILITY",
    "ONEDNN_MAX_CPU_ISA",
    "MKL_ENABLE_INSTRUCTIONS",
    "DRAN_BF16",
)

STAGES = ("network", "matching", "pnp", "refinement", "total")


def make_model(checkpoint: str | None, width: float):
    from dran_lightning.io.checkpoint import load_dran
    from dran_lightning.models import DRAN

    if checkpoint:
        return load_dran(None if checkpoint == "embedded" else checkpoint)
    torch.manual_seed(0)
    return DRAN(width=width)


def reference_query(loc, model, image_root, entry, candidates):
    """One query the reference way, on ``loc.device``; returns (pose, initial pose, status,
    timings): the refined pose is kept whatever it is, as the reference does."""
    from dran_lightning.geometry import Pose
    from dran_lightning.io.images import read_image
    from dran_lightning.localization.database import Keyframe, process_keyframe
    from dran_lightning.localization.features import prepare_image
    from dran_lightning.localization.localizer import synchronize
    from dran_lightning.localization.matching import best_per_cell, ratio_test_k
    from dran_lightning.localization.pnp import estimate_pose_pnp
    from dran_lightning.localization.refine import refine_pose

    opts, net, t = loc.options, loc.model.extractor, dict.fromkeys(STAGES, 0.0)
    db_options, device = loc.database_options(), loc.device
    tic = time.perf_counter()
    image, camera = prepare_image(read_image(image_root / entry.name), entry.camera(), 1024)
    # the reference runs PyTorch's default layout (channels-last is part of our design)
    out = net(image[None].to(device), hypercolumn=opts.hypercolumn)
    synchronize(device)
    t["network"] += time.perf_counter() - tic
    q_hc = out.hypercolumn[0]
    h, w = q_hc.shape[-2:]
    k = ratio_test_k(h, w, opts.ratio_factor)
    results = {}
    for index in candidates:
        tic = time.perf_counter()
        record = process_keyframe(model, index, image_root, net, db_options, device, None, False)
        kf = Keyframe(
            *(torch.from_numpy(x).to(device) for x in (record.p3d, record.hypercolumn)),
            tuple(torch.from_numpy(f).to(device) for f in record.features),
            tuple(torch.from_numpy(c).to(device) for c in record.confidences),
        )
        t["network"] += time.perf_counter() - tic
        tic = time.perf_counter()
        if opts.mode == "light":
            sub = loc.light_subset(len(kf.p3d))
            kf = Keyframe(
                kf.p3d[sub],
                kf.hypercolumn[sub],
                tuple(f[sub] for f in kf.features),
                tuple(c[sub] for c in kf.confidences),
            )
        q_flat, r = q_hc.reshape(q_hc.shape[0], -1), kf.hypercolumn
        if opts.center_hypercolumns:  # as ours (matching.py), so that the poses are the same
            mean = q_flat.mean(dim=1)
            q_flat = torch.nn.functional.normalize(q_flat - mean[:, None], dim=0)
            r = torch.nn.functional.normalize(r - mean, dim=-1)
        corr = r @ q_flat
        p2d, p3d, cells, scores = [], [], [], []
        for n in range(len(corr)):  # the reference's per-point loop
            top = torch.topk(corr[n], k)
            if opts.ratio**2 * top.values[0].item() >= top.values[-1].item():
                a = top.indices[0].item()
                p2d.append((4 * (a % w) + 1.5, 4 * (a // w) + 1.5))
                p3d.append(kf.p3d[n].tolist())
                cells.append(a)
                scores.append(top.values[0].item())
        if opts.unique_cells and p2d:  # as ours (rerank.py), so that the poses are the same
            keep = best_per_cell(torch.tensor(cells), torch.tensor(scores)).tolist()
            p2d = [x for x, kept in zip(p2d, keep) if kept]
            p3d = [x for x, kept in zip(p3d, keep) if kept]
        t["matching"] += time.perf_counter() - tic
        tic = time.perf_counter()
        max_error = opts.pnp_max_error * float(camera.size.max()) / 1024
        results[index] = (
            estimate_pose_pnp(
                np.array(p2d).reshape(-1, 2),
                np.array(p3d).reshape(-1, 3),
                camera,
                max_error=max_error,
                min_matches=opts.pnp_min_matches,
                min_inliers=opts.pnp_min_inliers,
                min_inlier_ratio=opts.pnp_min_inlier_ratio,
            ),
            kf,
        )
        t["pnp"] += time.perf_counter() - tic
    tic = time.perf_counter()
    ok = sorted(
        (c for c in candidates if results[c][0].success), key=lambda c: -results[c][0].num_inliers
    )
    if ok:
        init, kfs = results[ok[0]][0].q_from_world, [results[ok[0]][1]]
    else:
        top1 = candidates[0]
        init = Pose(
            torch.from_numpy(model.R_cam_from_world[top1]),
            torch.from_numpy(model.t_cam_from_world[top1]),
        )
        kfs = [results[c][1] for c in candidates]
    refined = refine_pose(
        loc.optimizers,
        kfs,
        [f[0] for f in out.features],
        [c[0] for c in out.confidences],
        camera,
        init,
        opts.levels,
    ).pose
    t["refinement"] = time.perf_counter() - tic
    t["total"] = sum(t[s] for s in STAGES[:-1])
    return (refined if refined is not None else init), init, "refined", t


def worker(args) -> dict:
    """Run one design on one benchmark in this process and report timings and peak memory."""
    from dran_lightning.commands.localize import compute_summary
    from dran_lightning.io.colmap import read_model
    from dran_lightning.io.lists import read_query_list
    from dran_lightning.localization import Localizer, LocalizerOptions

    torch.set_num_threads(args.threads)
    bench = Path(args.bench)
    mode = "light" if args.setting == "light" else "full"
    options = LocalizerOptions(
        mode=mode, lm_iters=args.lm_iters, compute_dtype=args.dtype, match_screen=args.screen,
        ratio_factor=args.ratio_factor,
    )  # fmt: skip
    hardware.retain_freed_memory()  # the allocator the dran command sets up
    loc = Localizer(
        make_model(args.checkpoint, args.width), options, args.device, None,
        {"storage": args.storage},
    )  # fmt: skip
    build = 0.0
    if args.design == "ours":
        tic = time.perf_counter()
        loc.load_map(bench / "sfm", bench / "images", bench / f"db-{mode}.h5", progress=False)
        build = time.perf_counter() - tic
        retrieved = {}
    else:  # the same candidates as ours (retrieval is a separate stage in the reference)
        retrieved = json.loads(Path(args.candidates).read_text())
    entries = read_query_list(bench / "queries_with_intrinsics.txt")[: args.num_queries]
    model = read_model(bench / "sfm")

    def run(entry):
        if args.design == "reference":
            return reference_query(loc, model, bench / "images", entry, retrieved[entry.name])
        res = loc.localize_list([entry], bench / "images")[0]
        retrieved[entry.name] = [model.index(n) for n in res.retrieved[: options.num_candidates]]
        return res.q_from_world, res.q_from_world_init, str(res.status), res.timings

    timings, poses, initial, statuses = [], {}, {}, {}
    with torch.no_grad():
        for _ in range(args.warmup):  # first-call costs (allocator, oneDNN primitives): untimed
            run(entries[0])
        for entry in entries:
            pose, init, status, t = run(entry)
            timings.append({s: t[s] for s in STAGES})
            poses[entry.name] = pose.matrix().tolist()
            initial[entry.name] = init.matrix().tolist()
            statuses[entry.name] = status
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "timings": timings,
        "poses": poses,
        "initial": initial,
        "statuses": statuses,
        "peak_mb": peak_mb,
        "build_s": build,
        "retrieved": retrieved,
        "paths": compute_summary(loc).split("; ", 1)[1],
    }


def run_worker(
    bench, design, setting, dtype, args, candidates: dict | None = None, screen: str = "auto"
) -> dict:
    extra = ["--screen", screen]
    if candidates is not None:
        path = Path(bench) / "candidates.json"
        path.write_text(json.dumps(candidates))
        extra += ["--candidates", str(path)]
    cmd = [
        sys.executable,
        __file__,
        *extra,
        "--worker",
        "--bench",
        str(bench),
        "--design",
        design,
        "--setting",
        setting,
        "--dtype",
        dtype,
        "--num-queries",
        str(args.num_queries),
        "--warmup",
        str(args.warmup),
        "--lm-iters",
        str(args.lm_iters),
        "--threads",
        str(args.threads),
        "--width",
        str(args.width),
        "--device",
        args.device,
        "--ratio-factor",
        str(args.ratio_factor),
        "--storage",
        args.storage,
    ] + (["--checkpoint", args.checkpoint] if args.checkpoint else [])
    env = dict(os.environ, **({hardware.ALLOCATOR_ENV: "system"} if design == "reference" else {}))
    out = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if out.returncode:
        raise RuntimeError(f"worker {design}/{setting}/{dtype} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def pose_difference(a: dict, b: dict, names=None) -> tuple[float, float]:
    """The largest rotation (deg) and translation differences of the poses ``names`` (default
    all) of two runs."""
    from dran_lightning.geometry import Pose

    worst_R = worst_t = 0.0
    for name in a if names is None else names:
        pa, pb = (Pose.from_matrix(torch.tensor(x[name], dtype=torch.float64)) for x in (a, b))
        dR, dt = (pa.inv() @ pb).magnitude()
        worst_R, worst_t = max(worst_R, float(dR)), max(worst_t, float(dt))
    return worst_R, worst_t


def parity(ref: dict, ours: dict) -> str:
    """How far our poses are from the reference design's: the PnP poses (the same matches and
    RANSAC give the same pose) and the final ones where ours accepted the refinement (the
    reference keeps every refined pose; ours falls back to PnP where its checks reject one)."""
    dR0, dt0 = pose_difference(ref["initial"], ours["initial"])
    refined = [n for n, status in ours["statuses"].items() if status == "refined"]
    line = f"max pose difference to the reference design: PnP {dR0:.3g} deg, {dt0:.3g} m"
    if refined:
        dR, dt = pose_difference(ref["poses"], ours["poses"], refined)
        line += f"; refined ({len(refined)} of {len(ours['statuses'])}) {dR:.3g} deg, {dt:.3g} m"
    kept = len(ours["statuses"]) - len(refined)
    return line + (f"; {kept} refinement(s) rejected by our checks" if kept else "")


def machine_description(device: str) -> str:
    """The CPU, its capability, the dispatch and the row passes (benchmark header)."""
    from dran_lightning.localization import native

    return f"{hardware.machine_summary(device)}; {native.status()}"


def run_label(dtype: str, screen: str) -> str:
    return "ours bfloat16" if dtype == "bfloat16" else f"ours f32 {screen}"


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="640x480, full setting, 1 query")
    p.add_argument("--checkpoint", default=None, help="'embedded', a path, or none: random DRAN")
    p.add_argument("--width", type=float, default=1.0, help="random DRAN width (no checkpoint)")
    p.add_argument("--num-queries", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1, help="untimed queries first (each design)")
    p.add_argument("--lm-iters", type=int, default=100)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu", help="cpu or cuda (both designs run there)")
    p.add_argument("--no-bf16", action="store_true")
    p.add_argument(
        "--ratio-factor",
        type=float,
        default=REFERENCE_RATIO_FACTOR,
        help="ratio-test rank factor of both designs: the reference's Aachen and CMU "
        "configurations use 0.12 (the default), RobotCar 0.006; LocalizerOptions' default is "
        "0.003",
    )
    p.add_argument(
        "--storage",
        choices=("exact", "compact"),
        default="exact",
        help="our map database's storage: exact (the float32 samples the reference design "
        "computes, so that both give the same PnP poses) or compact (the default of "
        "DatabaseOptions; benchmarks/bench_compact.py measures what it changes)",
    )
    p.add_argument(
        "--screens",
        nargs="+",
        choices=("auto", *SCREENS),
        default=["auto"],
        help="float32 rows, one per matching screen (auto: the dispatch's choice)",
    )
    p.add_argument("--screen", default="auto", help=argparse.SUPPRESS)
    p.add_argument("--sizes", nargs="+", default=["1024x768", "640x480"], help="WxH ...")
    p.add_argument("--settings", nargs="+", choices=("full", "light"), default=["full", "light"])
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--bench", help=argparse.SUPPRESS)
    p.add_argument("--candidates", help=argparse.SUPPRESS)
    p.add_argument("--design", choices=("ours", "reference"), help=argparse.SUPPRESS)
    p.add_argument("--setting", choices=("full", "light"), default="full", help=argparse.SUPPRESS)
    p.add_argument(
        "--dtype", choices=("float32", "bfloat16"), default="float32", help=argparse.SUPPRESS
    )
    args = p.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: no CUDA device is available")
    if args.worker:
        print(json.dumps(worker(args)))
        return
    from dran_lightning.world import export_scene

    if args.quick:
        args.num_queries = 1
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    settings = args.settings
    if args.quick:
        sizes, settings = [(640, 480)], ["full"]
    native_bf16 = hardware.capability(args.device).native_bf16
    runs = [("float32", screen) for screen in args.screens]
    runs += [] if args.no_bf16 or not native_bf16 else [("bfloat16", "none")]
    net = f"checkpoint {args.checkpoint}" if args.checkpoint else f"random DRAN width {args.width}"
    print(
        f"bench_localize: {net}, {args.device}, {args.threads} threads, "
        f"{args.num_queries} queries, N=5, ratio factor "
        f"{args.ratio_factor}, "
        f"LM {args.lm_iters} iters/level, our map database {args.storage}; "
        "seconds per query (mean)"
    )
    print(machine_description(args.device))
    if not (args.no_bf16 or native_bf16):
        print("no bfloat16 row: bf16 is not native here (DRAN_BF16=1 forces it)")
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            bench = export_scene(
                Path(tmp) / f"b{size[0]}",
                seed=0,
                num_db=8,
                queries_per_condition=args.num_queries,
                conditions=("day",),
                image_size=size,
            )
            for setting in settings:
                ours = [
                    (run_label(dtype, screen), run_worker(bench.root, "ours", setting, dtype, args,
                                                         screen=screen))
                    for dtype, screen in runs
                ]  # fmt: skip
                candidates = ours[0][1]["retrieved"]
                ref = run_worker(bench.root, "reference", setting, "float32", args, candidates)
                rows = [("reference", ref), *ours]
                print(f"\n{size[0]}x{size[1]} {setting}:")
                print(
                    f"  {'design':<16}"
                    + "".join(f"{s:>11}" for s in STAGES)
                    + f"{'speed-up':>10}{'peak MB':>9}"
                )
                base = np.mean([t["total"] for t in ref["timings"]])
                for label, r in rows:
                    mean = {s: np.mean([t[s] for t in r["timings"]]) for s in STAGES}
                    print(
                        f"  {label:<16}"
                        + "".join(f"{mean[s]:>11.3f}" for s in STAGES)
                        + f"{base / mean['total']:>9.2f}x{r['peak_mb']:>9.0f}"
                    )
                for label, r in rows[1:]:
                    print(f"  {label}: {parity(ref, r)}; database build {r['build_s']:.1f} s for "
                          f"8 keyframes (once); {r['paths']}")  # fmt: skip


if __name__ == "__main__":
    main()
