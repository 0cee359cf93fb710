"""Fine-tuning on one's own map, measured: before and after in the same run.

One staged set of ``benchmarks/bench_real.py`` is prepared as that benchmark prepares it (every
``--every``-th image a query, the map triangulated from the ground-truth poses of the others, so
the queries are not in the COLMAP model). Then

1. the queries are localized with the start checkpoint (``--checkpoint``, default the embedded
   weights);
2. the checkpoint is fine-tuned on the map with ``configs/finetune_colmap.yaml`` (``dran fit``
   in a subprocess: pairs of the model's images only; its CPU time is measured);
3. the queries are localized again with the fine-tuned checkpoint;
4. the procedural street of ``dran demo`` (same seed and sizes, R+P+A) is localized with both
   checkpoints: fine-tuning on a place should not unlearn the others.

The LM options are each checkpoint's (a fine-tuned one keeps those of its start) unless
``--lm-iters`` / ``--lm-damping`` are given.

    python benchmarks/bench_finetune.py [--set temple] [--steps 300] [--checkpoint CKPT]
        [--fit-arg=--data.init_args.resize=480 ...] [--output outputs/bench_finetune]

The fine-tuned checkpoint stays in ``OUTPUT/outputs/training/finetune_colmap/checkpoints/``.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_real  # noqa: E402 (the benchmark's own staging and localization)

CONFIG = ROOT / "configs" / "finetune_colmap.yaml"


def fine_tune(staged, start: str, steps: int, output: Path, extra: list[str]) -> tuple[Path, float]:
    """``dran fit`` of ``configs/finetune_colmap.yaml`` on the staged map, from ``start``.

    Returns:
        the last checkpoint and the CPU seconds of the fit (its process and its workers).
    """
    from dran_lightning.io.checkpoint import DEFAULT_CHECKPOINT

    init = DEFAULT_CHECKPOINT if start == bench_real.EMBEDDED else Path(start).resolve()
    output.mkdir(parents=True, exist_ok=True)
    command = [
        sys.executable, "-m", "dran_lightning.cli", "fit", "--config", str(CONFIG),
        f"--data.init_args.sfm={staged.work / 'sfm'}",
        f"--data.init_args.images={staged.work / 'images'}",
        f"--model.init_args.init_from={init}", f"--trainer.max_steps={steps}",
        f"--trainer.val_check_interval={steps}", *extra,
    ]  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(command, cwd=output, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return output / "outputs/training/finetune_colmap/checkpoints/last.ckpt", cpu


def demo_recall(checkpoints: dict[str, str], work: Path, lm: dict) -> None:
    """R+P+A on the street of ``dran demo`` with each checkpoint and the LM options ``lm``
    (over the checkpoint's), recall per condition."""
    from dran_lightning import hardware
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer, evaluate_poses
    from dran_lightning.world import export_scene

    bench = export_scene(work / "demo", seed=0, num_db=40, queries_per_condition=10,
                             conditions=("day", "night"), image_size=(640, 480))  # fmt: skip
    entries, gt = read_query_list(bench.queries), read_poses(bench.gt_poses)
    for name, checkpoint in checkpoints.items():
        hardware.retain_freed_memory()  # the allocator the dran command sets up
        loc = Localizer.from_checkpoint(checkpoint, mode="full", **lm)
        loc.load_map(bench.sfm, bench.images, work / f"demo_{name}.h5", progress=False)
        results = loc.localize_list(entries, bench.images)
        estimates = {r.name: r.colmap_pose() for r in results if r.q_from_world is not None}
        print(evaluate_poses(gt, estimates).format(f"-- procedural demo street, R+P+A, {name}"))


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--set", choices=sorted(bench_real.SETS), default="temple")
    p.add_argument("--checkpoint", default=bench_real.EMBEDDED, help="the start")
    p.add_argument("--steps", type=int, default=300, help="fine-tuning steps")
    p.add_argument("--fit-arg", action="append", default=[], help="more `dran fit` arguments")
    p.add_argument("--every", type=int, default=4, help="hold out every k-th image as a query")
    p.add_argument("--max-size", type=int, default=1024, help="longer image side")
    bench_real.add_lm_arguments(p)
    p.add_argument("--no-demo", action="store_true", help="skip the procedural street")
    p.add_argument("--output", type=Path, default=Path("outputs/bench_finetune"))
    args = p.parse_args()
    if not bench_real.DATA.is_dir():
        print(f"no data at {bench_real.DATA}: nothing to do")
        return
    import pycolmap

    pycolmap.logging.minloglevel = pycolmap.logging.WARNING
    with tempfile.TemporaryDirectory() as tmp:
        staged = bench_real.stage_set(args.set, Path(tmp), args.every, args.max_size)
        print(f"== {staged.describe()}")
        lm = bench_real.lm_options(args)
        evaluations = {}
        evaluation, _, title = bench_real.localize_queries(staged, args.checkpoint, "before", **lm)
        evaluations["before: " + args.checkpoint] = evaluation
        print(evaluation.format(title))

        tic = time.perf_counter()
        tuned, cpu = fine_tune(staged, args.checkpoint, args.steps, args.output, args.fit_arg)
        wall = time.perf_counter() - tic
        print(f"-- fine-tuned {args.steps} steps on the {len(staged.db_rows)} map images: "
              f"{cpu / 60:.1f} CPU minutes, {wall / 60:.1f} minutes wall -> {tuned}")  # fmt: skip

        evaluation, _, title = bench_real.localize_queries(staged, str(tuned), "after", **lm)
        evaluations["after: fine-tuned"] = evaluation
        print(evaluation.format(title))
        evaluations[bench_real.SIFT], title = bench_real.localize_sift(staged)
        print(evaluations[bench_real.SIFT].format(title))
        print(bench_real.per_query_table(evaluations))
        print(bench_real.summary(bench_real.set_results(args.set, evaluations)))
        if not args.no_demo:
            start = None if args.checkpoint == bench_real.EMBEDDED else args.checkpoint
            demo_recall({"before": start, "after": str(tuned)}, Path(tmp), lm)


if __name__ == "__main__":
    main()
