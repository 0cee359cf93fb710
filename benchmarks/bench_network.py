"""Time and peak memory of one query's DRANNet forward (all outputs) on the CPU, full width.

Compares, in the same run and on the same weights:
- one pass computing global descriptor + hypercolumn + features (ours) against separate passes per
  output (what the reference does: encoder re-run for each);
- float32 against bfloat16 autocast with channels-last input, with the largest output difference
  (only where bf16 is native, ``dran_lightning.hardware``; ``DRAN_BF16=1`` forces it).

Each configuration runs in a fresh subprocess so that peak RSS (VmHWM minus the RSS before the
forward) belongs to that forward alone.

    python benchmarks/bench_network.py            # 1024x768 and 640x480
    python benchmarks/bench_network.py --quick    # 320x240
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

MODES = ("single", "separate")
DTYPES = ("float32", "bfloat16")


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _outputs(net, image, mode, dtype):
    import torch

    compute_dtype = torch.bfloat16 if dtype == "bfloat16" else None
    if mode == "single":
        out = net(image, compute_dtype=compute_dtype)
        return [out.global_descriptor, out.hypercolumn, *out.features, *out.confidences]
    parts = [net(image, outputs=(name,), compute_dtype=compute_dtype) for name in
             ("global", "hypercolumn", "features")]  # fmt: skip
    return [parts[0].global_descriptor, parts[1].hypercolumn, *parts[2].features,
            *parts[2].confidences]  # fmt: skip


def child(width: int, height: int, mode: str, dtype: str, repeats: int, threads: int) -> dict:
    import torch

    from dran_lightning.models import DRANNet

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = DRANNet().eval()
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        before = _rss_kib("VmRSS")
        with open("/proc/self/clear_refs", "w") as clear:
            clear.write("5")  # reset VmHWM to the current RSS
        outputs = _outputs(net, image, mode, dtype)
        peak_mib = (_rss_kib("VmHWM") - before) / 1024
        del outputs
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            outputs = _outputs(net, image, mode, dtype)
            times.append(time.perf_counter() - start)
        result = {"time_s": statistics.median(times), "peak_mib": peak_mib}
        if mode == "separate" or dtype == "bfloat16":
            reference = _outputs(net, image, "single", "float32")
            result["max_abs_diff"] = max(
                (a - b).abs().max().item() for a, b in zip(outputs, reference)
            )
            result["min_cosine"] = min(
                torch.nn.functional.cosine_similarity(
                    a.double().flatten(), b.double().flatten(), 0
                ).item()
                for a, b in zip(outputs, reference)
            )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small size (320x240)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 = stable)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(**json.loads(args.child))))
        return
    from dran_lightning import hardware

    sizes = [(320, 240)] if args.quick else [(1024, 768), (640, 480)]
    repeats = 1 if args.quick else args.repeats
    dtypes = DTYPES if hardware.capability("cpu").native_bf16 else DTYPES[:1]
    print(f"DRANNet width 1.0, CPU, {args.threads} thread(s), median of {repeats}")
    print(hardware.machine_summary("cpu"))
    if len(dtypes) < len(DTYPES):
        print("no bfloat16 rows: bf16 is not native here (DRAN_BF16=1 forces it)")
    print(f"{'size':>9} {'dtype':>8} {'mode':>8} {'time s':>8} {'peak MiB':>9} {'max|diff|':>10}"
          f" {'min cos':>8}")  # fmt: skip
    for width, height in sizes:
        rows = {}
        for dtype in dtypes:
            for mode in MODES:
                spec = dict(width=width, height=height, mode=mode, dtype=dtype, repeats=repeats,
                            threads=args.threads)  # fmt: skip
                run = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)],
                                     capture_output=True, text=True, check=True)  # fmt: skip
                row = rows[dtype, mode] = json.loads(run.stdout.strip().splitlines()[-1])
                diff = f"{row['max_abs_diff']:.2e}" if "max_abs_diff" in row else "-"
                cos = f"{row['min_cosine']:.5f}" if "min_cosine" in row else "-"
                print(f"{width}x{height:<4} {dtype:>8} {mode:>8} {row['time_s']:8.2f} "
                      f"{row['peak_mib']:9.0f} {diff:>10} {cos:>8}", flush=True)  # fmt: skip
        for dtype in dtypes:
            single, separate = rows[dtype, "single"], rows[dtype, "separate"]
            print(f"  {width}x{height} {dtype}: separate / single time "
                  f"{separate['time_s'] / single['time_s']:.2f}x, peak memory "
                  f"{separate['peak_mib'] / max(single['peak_mib'], 1):.2f}x")  # fmt: skip
        if len(dtypes) < len(DTYPES):
            continue
        fp32, bf16 = rows["float32", "single"], rows["bfloat16", "single"]
        print(f"  {width}x{height} single pass: float32 / bfloat16 time "
              f"{fp32['time_s'] / bf16['time_s']:.2f}x, peak memory "
              f"{fp32['peak_mib'] / max(bf16['peak_mib'], 1):.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
