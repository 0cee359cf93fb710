"""Two ``dran localize`` processes started on one new ``--database`` both finish."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import torch

from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.file_lock import BuildLock
from dran_lightning.io.lists import read_poses
from dran_lightning.models import DRAN


@pytest.mark.slow
def test_two_processes_on_one_new_database(tmp_path):
    from dran_lightning.world import export_scene

    paths = export_scene(tmp_path / "b", seed=1, num_db=4, queries_per_condition=1,
                             image_size=(160, 120))  # fmt: skip
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), tmp_path / "tiny.ckpt")
    database = tmp_path / "db.h5"
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}

    def start(i: int) -> subprocess.Popen:
        args = ["localize", "--sfm", paths.sfm, "--images", paths.images, "--queries",
                paths.queries, "--output", tmp_path / f"poses{i}.txt", "--checkpoint",
                tmp_path / "tiny.ckpt", "--database", database, "--lm-iters", "2"]  # fmt: skip
        log = open(tmp_path / f"log{i}.txt", "w")
        return subprocess.Popen([sys.executable, "-m", "dran_lightning.cli", *map(str, args)],
                                stdout=log, stderr=subprocess.STDOUT, env=env)  # fmt: skip

    # Hold the build lock until both processes wait for it, so that they really overlap.
    lock = BuildLock(tmp_path / "db.h5.lock", timeout=60)
    lock.acquire()
    processes = [start(0), start(1)]
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            logs = [(tmp_path / f"log{i}.txt").read_text() for i in range(2)]
            if all("is being built by" in log for log in logs):
                break
            assert all(p.poll() is None for p in processes), logs
            time.sleep(0.2)
        else:
            raise AssertionError(f"the processes never waited for the lock: {logs}")
    finally:
        lock.release()
    codes = [p.wait(timeout=300) for p in processes]
    logs = [(tmp_path / f"log{i}.txt").read_text() for i in range(2)]
    assert codes == [0, 0], logs
    first, second = (read_poses(tmp_path / f"poses{i}.txt") for i in range(2))
    assert list(first) == list(second) and len(first) == 2
    for name, (q, t) in first.items():
        assert (q == second[name][0]).all() and (t == second[name][1]).all()
    assert database.is_file() and not database.with_name("db.h5.partial").exists()
