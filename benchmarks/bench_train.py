"""Seconds per localization training step and peak memory, against a naive LM baseline.

One step = siamese forward of both images, the unrolled coarse-to-fine LM (15 iterations per
level), the reprojection loss, backward, value clipping and the Adam update, as in
``DRANLocalizationModule``. Compared in the same run, on the same weights and batch:

- ``ours``: the closed-form 2x6 pose Jacobian of ``FeatureMetricLM``;
- ``naive``: the same LM with the Jacobian by forward-mode autograd (``autograd_jacobian``),
  evaluated in float64 and cast back (in float32 it raises a dtype error inside ``jacfwd``);
- ``naive+anomaly`` (``--anomaly``): plus ``torch.autograd.set_detect_anomaly(True)``, which the
  reference's train.py leaves on.

Each configuration runs in its own subprocess so that the peak memory is its own (CPU: peak RSS
growth over the process before the first step; CUDA: ``max_memory_allocated``). The times come
from one more subprocess that alternates the configurations step by step, so that both see the
same machine load (this CPU is shared); the best of ``--steps`` is reported.

    python benchmarks/bench_train.py            # full width, 512x512 crops, batch 1 (the paper)
    python benchmarks/bench_train.py --quick    # width 0.25, 128x128
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CONFIGS = ("ours", "naive", "naive+anomaly")


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def make_batch(batch: int, size: int, num_points: int, seed: int = 0):
    """A deterministic batch in the pair layout: smooth random images, points in front."""
    import torch
    import torch.nn.functional as F

    from dran_lightning.geometry import Pose

    g = torch.Generator().manual_seed(seed)

    def image():
        noise = torch.rand(batch, 3, size // 8, size // 8, generator=g)
        return F.interpolate(noise, size=size, mode="bilinear", align_corners=False)

    f, c = 0.9 * size, (size - 1) / 2
    camera = torch.tensor([size, size, f, f, c, c, 0, 0, 0, 0.0]).repeat(batch, 1)
    uv = torch.rand(batch, num_points, 2, generator=g) * (size - 1)
    depth = 3 + 3 * torch.rand(batch, num_points, 1, generator=g)
    p3d = torch.cat([(uv - c) / f * depth, depth], -1)
    gt = Pose.from_aa(
        (torch.rand(batch, 3, generator=g) - 0.5) * 0.1, (torch.rand(batch, 3, generator=g) - 0.5)
    )
    init = Pose.from_aa(torch.zeros(batch, 3), gt.t * 0.8)
    view = {"camera": camera, "T_w2cam": torch.eye(4).repeat(batch, 1, 1)}
    return {
        "ref": {**view, "image": image(), "points3D": p3d},
        "query": {**view, "image": image()},
        "T_r2q_gt": gt.matrix(),
        "T_r2q_init": init.matrix(),
    }


def _setup(args: argparse.Namespace):
    import torch

    from dran_lightning.lit import DRANLocalizationModule
    from dran_lightning.models import DRANConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    module = DRANLocalizationModule(
        network=DRANConfig(width=args.width, num_iters=args.iters), lr=5e-6
    ).to(device)
    batch = {
        k: {kk: vv.to(device) for kk, vv in v.items()} if isinstance(v, dict) else v.to(device)
        for k, v in make_batch(args.batch, args.size, args.points).items()
    }
    optimizer = module.configure_optimizers()
    params = [p for p in module.parameters() if p.requires_grad]

    def step(config: str) -> float:
        from dran_lightning.optim import analytic_jacobian

        jacobian = naive_jacobian if config.startswith("naive") else analytic_jacobian
        for lm in module.model.optimizer:
            lm.jacobian_fn = jacobian
        torch.autograd.set_detect_anomaly(config.endswith("anomaly"))
        start = time.perf_counter()
        _, loss, _ = module(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.total.mean().backward()
        torch.nn.utils.clip_grad_value_(params, 1.0)
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    return device, step


def naive_jacobian(camera, pose, p3d, p3d_cam):
    """``autograd_jacobian`` evaluated in float64 (it fails in float32), cast back."""
    from dran_lightning.optim import autograd_jacobian

    args = (camera.double(), pose.double(), p3d.double(), p3d_cam.double())
    return autograd_jacobian(*args).to(p3d.dtype)


def child_memory(config: str, args: argparse.Namespace) -> dict:
    import torch

    device, step = _setup(args)
    before = _rss_kib("VmRSS")
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    step(config)
    step(config)
    if device.type == "cuda":
        return {"peak_mib": torch.cuda.max_memory_allocated() / 2**20}
    return {"peak_mib": (_rss_kib("VmHWM") - before) / 1024}


def child_times(configs: list[str], args: argparse.Namespace) -> dict:
    _, step = _setup(args)
    for config in configs:  # warm-up (allocations, lazy inits)
        step(config)
    times = {config: [] for config in configs}
    for _ in range(args.steps):
        for config in configs:
            times[config].append(step(config))
    return {config: min(t) for config, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="width 0.25, 128x128 crops")
    parser.add_argument("--size", type=int, default=None, help="crop size (default 512)")
    parser.add_argument("--width", type=float, default=None, help="network width (default 1)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--points", type=int, default=512)
    parser.add_argument("--iters", type=int, default=15, help="LM iterations per level")
    parser.add_argument("--steps", type=int, default=2, help="timed steps (best of)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--anomaly", action="store_true", help="also run naive+anomaly")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.size = args.size or (128 if args.quick else 512)
    args.width = args.width or (0.25 if args.quick else 1.0)
    configs = list(CONFIGS if args.anomaly else CONFIGS[:2])
    if args.child == "times":
        print(json.dumps(child_times(configs, args)))
        return
    if args.child:
        print(json.dumps(child_memory(args.child, args)))
        return

    def run(child: str) -> dict:
        out = subprocess.run(
            [sys.executable, __file__, *sys.argv[1:], "--child", child],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        return json.loads(out.stdout.strip().splitlines()[-1])

    peaks = {config: run(config)["peak_mib"] for config in configs}
    times = run("times")
    print(
        f"training step, width {args.width}, {args.size}x{args.size}, batch {args.batch}, "
        f"{args.points} points, {args.iters} LM iterations x 3 levels, {args.device}, "
        f"{args.threads} threads, best of {args.steps} interleaved steps"
    )
    for config in configs:
        print(
            f"  {config:14s} {times[config]:8.3f} s/step  peak {peaks[config]:8.1f} MiB  "
            f"x{times[config] / times['ours']:.2f} time vs ours"
        )


if __name__ == "__main__":
    main()
