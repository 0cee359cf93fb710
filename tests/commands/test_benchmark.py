"""``dran benchmark`` on tiny datasets in each benchmark's published layout: end to end, the
submission's names, the per-query log, per-camera retrieval, resuming after a kill, the recall
table."""

import argparse
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from dran_lightning.cli import main
from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.lists import read_poses, write_poses
from dran_lightning.io.result_files import partial_path
from dran_lightning.models import DRAN

from .benchmark_layouts import WRITERS
from .test_localize_runs import ROOT, records

PARTS = {"aachen": ["aachen"], "cmu": ["slice2", "slice8"], "robotcar": ["night", "sun"]}
SUBMISSION_NAMES = {  # the first query of each layout as visuallocalization.net names it
    "aachen": "IMG_0000.jpg",
    "cmu": "img_00200_c0_1303398488112687us.jpg",
    "robotcar": "left/1418235223451115.jpg",
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench_model") / "tiny.ckpt"
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), path)
    return path


def args_for(name, layout, out, tiny, *extra):
    slices = ["--slices", "2", "8"] if name == "cmu" else []  # slice 8: a training slice
    return ["benchmark", name, *slices, "--root", str(layout.root), "--maps", str(layout.maps),
            "--output", str(out), "--checkpoint", str(tiny),
            "--database-dir", str(layout.root.parent / "databases"),
            "--lm-iters", "2", "--num-candidates", "2", *extra]  # fmt: skip


def gt_args(name, layout, tmp):
    """Aachen's ground truth as a user file in submission names, RobotCar's in query names;
    CMU's is the training slice's camera-poses/."""
    if name == "cmu":
        return []
    gt = {}
    for part_gt in layout.gt.values():
        for query, pose in part_gt.items():
            gt[query.rsplit("/", 1)[1] if name == "aachen" else query] = pose
    write_poses(tmp / f"{name}_gt.txt", gt)
    return ["--gt", str(tmp / f"{name}_gt.txt")]


@pytest.fixture(scope="module", params=sorted(WRITERS))
def finished(request, tmp_path_factory, tiny):
    """A benchmark written and run once, uninterrupted: (name, layout, output, stdout)."""
    name = request.param
    tmp = tmp_path_factory.mktemp(name)
    layout = WRITERS[name](tmp)
    out = tmp / "results"
    code, stdout = _run(args_for(name, layout, out, tiny, *gt_args(name, layout, tmp)))
    assert code == 0, stdout
    return name, layout, out, stdout


def _run(args):
    """``main(args)`` with its stdout."""
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(args)
    return code, buffer.getvalue()


def test_the_submission_names_every_query_as_the_benchmark_does(finished):
    name, layout, out, _ = finished
    submission = read_poses(out / f"dran_{name}_submission.txt")
    assert list(layout.queries) == PARTS[name]
    queries = [q for part in PARTS[name] for q in layout.queries[part]]
    if name == "robotcar":  # <camera>/<basename>
        expected = ["/".join(q.split("/")[1:]) for q in queries]
    else:  # basenames
        expected = [q.rsplit("/", 1)[-1] for q in queries]
    assert list(submission) == expected  # one line per query, parts concatenated in order
    assert expected[0] == SUBMISSION_NAMES[name]
    for part, names in layout.queries.items():
        poses = read_poses(out / "parts" / f"{part}.txt")
        assert list(poses) == names  # the part's file in query names


def test_the_log_says_where_each_camera_came_from(finished):
    name, layout, out, _ = finished
    logged = {}
    for part in layout.queries:
        for r in records(out / "parts" / f"{part}.jsonl"):
            logged[r["name"]] = r
            assert r["status"] != "failed", r
    assert {n: r["intrinsics"] for n, r in logged.items()} == layout.cameras
    if name == "robotcar":  # per-camera retrieval: a left query retrieves left keyframes only
        for query, r in logged.items():
            camera = query.split("/")[1]
            assert r["retrieved"] and all(
                k.startswith(f"overcast-reference/{camera}/") for k in r["retrieved"]
            )
    listed = (out / "queries").glob("*_queries_with_intrinsics.txt")
    assert sorted(p.name.split("_")[0] for p in listed) == sorted(layout.queries)


def test_queries_without_intrinsics_are_counted(finished):
    name, _, _, stdout = finished
    line = "aachen: 2 queries have no intrinsics in the benchmark's files: camera from EXIF for 1"
    assert (line in stdout) == (name == "aachen")


def test_the_recall_table_is_printed(finished):
    name, layout, _, stdout = finished
    evaluated = sum(len(gt) for part, gt in layout.gt.items() if name != "cmu" or part == "slice8")
    assert f"against the ground truth of {evaluated} queries" in stdout
    groups = {"aachen": ["day", "night"], "cmu": ["all"], "robotcar": ["night", "sun"]}[name]
    table = stdout[stdout.index("against the ground truth") :]
    for group in groups:
        assert f"\n{group} " in table
    assert "0.25m,2deg" in table


def test_a_rerun_skips_the_finished_parts(finished, tiny):
    name, layout, out, _ = finished
    before = (out / f"dran_{name}_submission.txt").read_text()
    code, stdout = _run(args_for(name, layout, out, tiny))
    assert code == 0
    for part, queries in layout.queries.items():
        assert f"{part}: all {len(queries)} queries done" in stdout
    assert (out / f"dran_{name}_submission.txt").read_text() == before


def test_the_submission_as_ground_truth_has_full_recall(finished, tiny):
    name, layout, out, _ = finished  # the names of the user's file are joined to the queries
    submission = out / f"dran_{name}_submission.txt"
    code, stdout = _run(args_for(name, layout, out, tiny, "--gt", str(submission)))
    assert code == 0
    total = sum(map(len, layout.queries.values()))
    assert f"recall of {total} poses against the ground truth of {total} queries" in stdout
    table = stdout[stdout.index("against the ground truth") :]
    assert re.search(rf"\nall +{total} +100.0% +100.0% +100.0% +0.000 +0.00\n", table), table


def test_other_settings_are_refused_in_the_same_folder(finished, tiny, capsys):
    name, layout, out, _ = finished
    assert main(args_for(name, layout, out, tiny, "--ratio-factor", "0.5")) == 2
    err = capsys.readouterr().err
    assert "holds results of other settings" in err and "localizer.ratio_factor" in err


def test_a_killed_run_resumes_to_the_same_submission(finished, tiny, tmp_path):
    name, layout, full, _ = finished
    out = tmp_path / "results"
    cmd = [sys.executable, "-m", "dran_lightning.cli", *args_for(name, layout, out, tiny)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    first = partial_path(out / "parts" / f"{next(iter(layout.queries))}.jsonl")  # while it runs
    deadline = time.monotonic() + 240
    while not (first.is_file() and first.read_text().count("\n") >= 1):
        if process.poll() == 0:  # done (its partial files moved into place) before a look
            pytest.skip("the run ended before the signal")
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=240)
    if process.returncode == 0:
        pytest.skip("the run ended before the signal")
    assert process.returncode == 128 + signal.SIGTERM, stderr
    assert "interrupted by SIGTERM" in stderr and "rerun the same command" in stderr
    done = read_poses(out / f"dran_{name}_submission.txt")  # written on the way out
    total = sum(map(len, layout.queries.values()))
    assert 1 <= len(done) < total

    code, stdout = _run(args_for(name, layout, out, tiny))
    assert code == 0
    skipped = 0  # the signal may come inside a part or between two: count the skips of all
    for part, queries in layout.queries.items():
        if f"{part}: all {len(queries)} queries done" in stdout:
            skipped += len(queries)
        else:
            todo = re.search(rf"{part}: (\d+) of {len(queries)} queries to localize", stdout)
            skipped += len(queries) - int(todo.group(1))
    assert skipped == len(done)
    resumed = read_poses(out / f"dran_{name}_submission.txt")
    expected = read_poses(full / f"dran_{name}_submission.txt")
    assert list(resumed) == list(expected)
    for key, (q, t) in expected.items():
        np.testing.assert_allclose(resumed[key][0], q, atol=1e-9)
        np.testing.assert_allclose(resumed[key][1], t, atol=1e-9)
    logged = [
        r["name"] for part in layout.queries for r in records(out / "parts" / f"{part}.jsonl")
    ]
    assert sorted(logged) == sorted(q for qs in layout.queries.values() for q in qs)


@pytest.mark.parametrize(
    ("name", "values"),
    [
        ("aachen", {"retrieval_top_k": 50, "num_candidates": 5, "ratio_factor": 0.003,
                    "lm_iters": 150, "whitening": "auto"}),
        ("cmu", {"retrieval_top_k": 10, "num_candidates": 5, "ratio_factor": 0.003,
                 "lm_iters": 100, "whitening": "pca"}),
        ("robotcar", {"retrieval_top_k": 20, "num_candidates": 5, "ratio_factor": 0.003,
                      "lm_iters": 100, "whitening": "pca"}),
    ],
)  # fmt: skip
def test_each_benchmark_runs_with_the_papers_settings(name, values, capsys, tmp_path):
    import yaml

    args = ["benchmark", name, "--root", str(tmp_path), "--output", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as info:
        main([*args, "--print_config"])
    assert info.value.code == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert {k: config["options"][k] for k in values} == values
    with pytest.raises(SystemExit):  # the command line overrides the file
        main([*args, "--lm-iters", "7", "--print_config"])
    assert yaml.safe_load(capsys.readouterr().out)["options"]["lm_iters"] == 7


def test_slice_numbers_and_ranges():
    from dran_lightning.commands.benchmark import slice_numbers

    assert slice_numbers("7") == (7,)
    assert slice_numbers("2-5") == (2, 3, 4, 5)
    for bad in ("x", "5-2", "2-"):
        with pytest.raises(argparse.ArgumentTypeError):
            slice_numbers(bad)


def test_options_of_another_benchmark_are_refused(tmp_path, capsys):
    args = ["benchmark", "aachen", "--root", str(tmp_path), "--output", str(tmp_path / "o")]
    assert main([*args, "--slices", "2"]) == 2
    assert "--slices is an option of dran benchmark cmu, not of aachen" in capsys.readouterr().err
