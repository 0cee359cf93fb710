"""The benchmark ``dran demo`` localizes, for the studies that run on it (``bench_ratio_test.py``,
``bench_presets.py``): the command-line arguments they share and the rendering."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DAY, NIGHT = "query/day", "query/night"


def add_arguments(parser: argparse.ArgumentParser, name: str, report: str) -> None:
    """``--output`` (default ``outputs/<name>``), ``--quick``, ``--seed``, ``--threads`` and
    ``--table`` (print the table of a ``report`` JSON file again)."""
    parser.add_argument("--output", type=Path, default=ROOT / "outputs" / name)
    parser.add_argument("--quick", action="store_true", help="16 keyframes, 4 + 4 queries")
    parser.add_argument("--seed", type=int, default=0, help="benchmark seed (the demo's: 0)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--table", type=Path, help=f"only print the table of a {report}")


def printed_table(args: argparse.Namespace, table: Callable[[dict], str]) -> bool:
    """With ``--table``, print it and say so; else apply ``--threads``."""
    if args.table:
        print(table(json.loads(args.table.read_text())))
        return True
    if args.threads:
        torch.set_num_threads(args.threads)
    return False


def render(args: argparse.Namespace):
    """The demo's street under ``<output>/benchmark`` (40 day keyframes, 10 day + 10 night
    queries at 640x480; ``--quick``: 16, 4 + 4 at 320x240): ``ExportPaths``."""
    from dran_lightning.world import export_scene

    return export_scene(
        args.output / "benchmark", seed=args.seed, num_db=16 if args.quick else 40,
        queries_per_condition=4 if args.quick else 10, conditions=("day", "night"),
        image_size=(320, 240) if args.quick else (640, 480),
    )  # fmt: skip


def recall_row(evaluation) -> dict:
    """Per condition of an ``Evaluation``: recall (percent per threshold) and median errors."""
    return {
        condition: {
            "recall": [round(100 * r, 1) for r in stats.recall],
            "median_t": stats.median_t,
            "median_R": stats.median_R,
        }
        for condition, stats in evaluation.stats.items()
    }
