"""``dran localize`` runs: results written as they come, interruption, --resume, pairs files,
prior poses, several query lists and a separate query image root."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dran_lightning.cli import main
from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.lists import (
    read_pairs,
    read_poses,
    read_query_list,
    write_poses,
    write_query_list,
)
from dran_lightning.io.result_files import partial_path
from dran_lightning.models import DRAN

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("runs")
    paths = export_scene(root / "b", seed=3, num_db=5, queries_per_condition=3,
                             image_size=(160, 120))  # fmt: skip
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), root / "tiny.ckpt")
    return paths, root


def args_for(paths, root, out, *extra):
    return ["localize", "--sfm", str(paths.sfm), "--images", str(paths.images),
            "--queries", str(paths.queries), "--output", str(out),
            "--checkpoint", str(root / "tiny.ckpt"), "--database", str(root / "db.h5"),
            "--lm-iters", "2", "--num-candidates", "2", *extra]  # fmt: skip


def records(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


@pytest.fixture(scope="module")
def uninterrupted(bench):
    paths, root = bench
    out = root / "full" / "poses.txt"
    assert main(args_for(paths, root, out, "--log", str(out.with_suffix(".jsonl")))) == 0
    return read_poses(out), records(out.with_suffix(".jsonl"))


def test_the_log_holds_one_record_per_query(bench, uninterrupted):
    paths, _ = bench
    poses, log = uninterrupted
    names = [e.name for e in read_query_list(paths.queries)]
    assert [r["name"] for r in log] == names
    for r in log:
        assert set(r) >= {"status", "retrieved", "retrieval_scores", "candidates", "timings", "lm"}
        assert len(r["retrieved"]) == len(r["retrieval_scores"]) >= 2
        assert all(isinstance(inliers, int) for _, inliers in r["candidates"])
        if r["lm"] is not None:
            assert len(r["lm"]["costs"]) == len(r["lm"]["levels"]) == 3
    assert list(poses) == [r["name"] for r in log if r["qvec"] is not None]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_run_keeps_its_work_and_resumes_to_the_same_poses(
    bench, uninterrupted, tmp_path, sig
):
    paths, root = bench
    out, log = tmp_path / "poses.txt", tmp_path / "log.jsonl"
    shutil.copy(root / "db.h5", tmp_path / "db.h5")  # the map database is built already
    cmd = [
        sys.executable,
        "-m",
        "dran_lightning.cli",
        *args_for(paths, root, out, "--log", str(log)),
    ]
    cmd[cmd.index("--database") + 1] = str(tmp_path / "db.h5")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 240
    running = partial_path(log)  # the run writes there until it ends
    while not (running.is_file() and running.read_text().count("\n") >= 1):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=240)
    done = records(log)
    total = len(uninterrupted[1])
    if process.returncode == 0:  # the last query finished before the signal arrived
        pytest.skip("the run ended before the signal")
    assert process.returncode == 128 + sig, stderr
    assert f"interrupted by {signal.Signals(sig).name} after {len(done)} of {total}" in stderr
    assert f"localized {sum(r['status'] != 'failed' for r in done)} / {len(done)}" in stdout
    assert 1 <= len(done) < total
    assert not running.exists()  # moved into place at the interruption
    assert list(read_poses(out)) == [r["name"] for r in done if r["qvec"] is not None]

    args = args_for(paths, root, out, "--log", str(log), "--resume")
    args[args.index("--database") + 1] = str(tmp_path / "db.h5")
    assert main(args) == 0
    resumed = read_poses(out)
    expected = uninterrupted[0]
    assert list(resumed) == list(expected)
    for name, (q, t) in expected.items():
        np.testing.assert_allclose(resumed[name][0], q, atol=1e-9)
        np.testing.assert_allclose(resumed[name][1], t, atol=1e-9)
    assert [r["name"] for r in records(log)] == [r["name"] for r in uninterrupted[1]]


def test_a_cut_off_last_line_is_dropped_on_resume(bench, uninterrupted, tmp_path):
    paths, root = bench
    out, log = tmp_path / "poses.txt", tmp_path / "log.jsonl"
    full_log = (root / "full" / "poses.jsonl").read_text().splitlines(keepends=True)
    log.write_text("".join(full_log[:2]) + full_log[2][:15])  # killed while writing record 3
    first_two = [json.loads(line)["name"] for line in full_log[:2]]
    poses = (root / "full" / "poses.txt").read_text().splitlines(keepends=True)
    out.write_text("".join(line for line in poses if line.split()[0] in first_two))
    assert main(args_for(paths, root, out, "--log", str(log), "--resume")) == 0
    assert list(read_poses(out)) == list(uninterrupted[0])


def test_unusable_outputs_fail_before_the_first_query(bench, tmp_path, capsys):
    paths, root = bench
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("")
    for out in (tmp_path / "a_dir", tmp_path / "a_file" / "poses.txt"):
        args = args_for(paths, root, out)
        args[args.index("--database") + 1] = str(tmp_path / "never.h5")
        assert main(args) == 2
        err = capsys.readouterr().err
        assert str(out) in err and ("is a directory" in err or "is a file" in err)
        assert not (tmp_path / "never.h5").exists()  # nothing ran


def test_exported_pairs_give_the_same_poses(bench, uninterrupted, tmp_path):
    paths, root = bench
    pairs = tmp_path / "pairs.txt"
    assert main(args_for(paths, root, tmp_path / "a.txt", "--export-pairs", str(pairs))) == 0
    exported = read_pairs(pairs)
    assert list(exported) == [r["name"] for r in uninterrupted[1]]
    assert all(len(v) == 5 for v in exported.values())  # retrieval_top_k of a 5-image map
    assert main(args_for(paths, root, tmp_path / "b.txt", "--pairs", str(pairs))) == 0
    from_pairs = read_poses(tmp_path / "b.txt")
    assert from_pairs.keys() == uninterrupted[0].keys()
    for name, (q, t) in uninterrupted[0].items():
        np.testing.assert_allclose(from_pairs[name][0], q, atol=1e-9)
        np.testing.assert_allclose(from_pairs[name][1], t, atol=1e-9)


def test_pairs_with_unknown_images_or_missing_queries(bench, tmp_path, capsys):
    paths, root = bench
    names = [e.name for e in read_query_list(paths.queries)]
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{names[0]} db/0000.png\n{names[0]} db/9999.png\n")
    assert main(args_for(paths, root, tmp_path / "p.txt", "--pairs", str(bad))) == 2
    assert "db/9999.png" in capsys.readouterr().err
    partial = tmp_path / "partial.txt"
    partial.write_text(f"{names[0]} db/0000.png\n{names[0]} db/0001.png\n")
    log = tmp_path / "log.jsonl"
    # the queries without pairs could not be attempted: exit status 3
    assert main(args_for(paths, root, tmp_path / "p.txt", "--pairs", str(partial),
                         "--log", str(log))) == 3  # fmt: skip
    got = records(log)
    assert got[0]["retrieved"] == ["db/0000.png", "db/0001.png"]
    assert all(r["status"] == "failed" and "no candidate keyframes" in r["message"]
               for r in got[1:])  # fmt: skip


def test_prior_poses_several_lists_and_a_query_image_root(bench, tmp_path):
    paths, root = bench
    entries = read_query_list(paths.queries)
    queries = tmp_path / "queries"
    shutil.copytree(paths.images / "query", queries / "query")
    (tmp_path / "lists").mkdir()
    write_query_list(tmp_path / "lists" / "a_queries.txt", entries[:2])
    write_query_list(tmp_path / "lists" / "b_queries.txt", entries[2:])
    gt = read_poses(paths.gt_poses)
    priors = tmp_path / "priors.txt"
    write_poses(priors, dict(list(gt.items())[1:]))
    out, log = tmp_path / "poses.txt", tmp_path / "log.jsonl"
    args = args_for(paths, root, out, "--prior-poses", str(priors), "--log", str(log),
                    "--query-images", str(queries))  # fmt: skip
    args[args.index("--queries") + 1] = str(tmp_path / "lists" / "*_queries.txt")
    assert main(args) == 3  # the first query, without a prior, could not be attempted
    got = records(log)
    assert [r["name"] for r in got] == [e.name for e in entries]
    assert got[0]["status"] == "failed" and "no prior pose" in got[0]["message"]
    assert all(r["status"] in ("refined", "prior_only") and r["retrieved"] == [] for r in got[1:])
    assert all(r["qvec_init"] == pytest.approx(list(gt[r["name"]][0])) for r in got[1:])
