"""Two CPU processes (DDP over gloo) through the ``dran`` command as a user types it: the map
database, ``dran predict`` and ``dran fit`` give what one process gives."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dran_lightning.io.checkpoint import load_dran
from dran_lightning.localization import Localizer

DRAN = Path(sys.executable).with_name("dran")
#: One thread per process, so that one process and two compute alike on two cores.
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
TWO = ["--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp"]


def dran(*args, cwd: Path) -> str:
    run = subprocess.run([str(DRAN), *map(str, args)], cwd=cwd, env=ENV, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    assert run.returncode == 0, f"dran {' '.join(map(str, args))}:\n{run.stderr[-4000:]}"
    return run.stderr


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("street")
    return export_scene(root / "b", seed=3, num_db=8, queries_per_condition=2,
                            image_size=(320, 240))  # fmt: skip


def test_two_processes_predict_and_build_what_one_does(street, tmp_path):
    """The embedded weights on a small street: the database the two ranks build (each its share
    of the keyframes) is the one-process file byte for byte, and so are the poses."""

    def predict(name: str, *processes: str) -> Path:
        out = tmp_path / name
        dran("predict", "--config", "localize_predict.yaml", "--trainer.accelerator=cpu",
             *processes, f"--trainer.default_root_dir={out}",
             f"--trainer.callbacks.init_args.output={out}/poses.txt",
             f"--model.init_args.sfm={street.sfm}", f"--model.init_args.images={street.images}",
             f"--model.init_args.database={out}/database.h5",
             f"--data.init_args.queries={street.queries}",
             f"--data.init_args.images={street.images}", cwd=tmp_path)  # fmt: skip
        return out

    one, two = predict("one"), predict("two", *TWO)
    assert (two / "database.h5").read_bytes() == (one / "database.h5").read_bytes()
    assert not list(two.glob("database.h5.rank*.partial"))
    status = (one / "poses.txt.status.tsv").read_text().splitlines()
    assert [line.split("\t")[0] for line in status] == list(street.query_names)
    assert sum(line.split("\t")[1] in ("refined", "pnp_only") for line in status) >= 2
    assert (two / "poses.txt.status.tsv").read_text().splitlines() == status
    assert (two / "poses.txt").read_text() == (one / "poses.txt").read_text()


FIT = """\
trainer:
  max_steps: 6
  val_check_interval: 6
  limit_val_batches: 1.0
  logger: {{class_path: pytorch_lightning.loggers.CSVLogger, init_args: {{save_dir: {out}}}}}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {{dirpath: {out}/checkpoints, save_last: true, save_top_k: 0}}
model:
  init_args:
    network: {{width: 0.125}}
data:
  init_args: {{num_workers: 0, val_pairs: 8}}
"""


def _validation(folder: Path) -> dict[str, float]:
    (metrics,) = folder.glob("*/version_0/metrics.csv")
    rows = [r for r in csv.DictReader(metrics.open()) if r.get("val/median/reproj_px")]
    return {k: float(v) for k, v in rows[-1].items() if k.startswith("val/") and v}


def test_a_two_process_fit_trains_as_one_process_does(tmp_path):
    """``dran fit`` with DDP: checkpoints that ``Localizer.from_checkpoint`` loads, validation on
    the same samples (the initial errors agree) and a validation error within the spread of
    two one-process runs with different seeds and the same number of samples per step."""

    def fit(name: str, seed: int, *processes: str) -> Path:
        out = tmp_path / name
        out.mkdir()
        (out / "fit.yaml").write_text(FIT.format(out=out))
        dran("fit", "--config", "synthetic_localization.yaml", "--config", out / "fit.yaml",
             f"--seed_everything={seed}", f"--trainer.default_root_dir={out}", *processes,
             cwd=tmp_path)  # fmt: skip
        return out

    # the same samples per step: 4 in one process, 2 on each of two
    ones = [
        _validation(fit(f"one{seed}", seed, "--data.init_args.batch_size=4")) for seed in (0, 1)
    ]
    out = fit("two", 0, "--data.init_args.batch_size=2", *TWO)
    two = _validation(out)
    key = "val/median/reproj_px"
    low, high = sorted(run[key] for run in ones)
    spread = high - low
    assert low - spread <= two[key] <= high + spread, (two[key], low, high)
    init = "val/median/reproj_px/init"  # the same 8 validation pairs, split over the ranks
    assert two[init] == pytest.approx(ones[0][init], rel=1e-5)
    last = out / "checkpoints" / "last.ckpt"
    localizer = Localizer.from_checkpoint(last)
    weights = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    trained = load_dran(last).state_dict()
    assert all(torch.equal(trained[k], weights[f"model.{k}"]) for k in trained)
    assert localizer.model.extractor.width == 0.125
