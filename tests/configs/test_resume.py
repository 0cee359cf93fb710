"""A fit killed with SIGKILL resumes from the last.ckpt that the shipped configs write every N
steps (tests/configs/test_configs.py), to the same weights as an uninterrupted fit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from dran_lightning.commands.lightning import run_lightning_cli

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


def _tiny_config(path: Path, checkpoints: Path, kill_at: int | None = None) -> Path:
    """synthetic_localization.yaml at a test's size, its checkpoint callback every 2 steps."""
    config = yaml.safe_load((CONFIGS / "synthetic_localization.yaml").read_text())
    trainer = config["trainer"]
    trainer.update(max_steps=10, logger=False, num_sanity_val_steps=0, limit_val_batches=0,
                   default_root_dir=str(path.with_suffix("")))  # fmt: skip
    (checkpoint,) = [c for c in trainer["callbacks"] if c["class_path"].endswith("ModelCheckpoint")]
    checkpoint["init_args"].update(dirpath=str(checkpoints), every_n_train_steps=2)
    trainer["callbacks"] = [checkpoint]
    if kill_at is not None:
        trainer["callbacks"].append(
            {"class_path": "tests.configs.sigkill.SigkillAtStep", "init_args": {"step": kill_at}}
        )
    config["model"]["init_args"]["init_from"] = None
    config["model"]["init_args"]["network"].update(num_iters=2, width=0.125)
    config["data"]["init_args"].update(image_size=[96, 64], max_num_points3D=64, batch_size=1,
                                       num_workers=0, train_pairs=16)  # fmt: skip
    path.write_text(yaml.safe_dump(config))
    return path


@pytest.mark.slow
def test_sigkilled_fit_resumes_from_last_ckpt(tmp_path):
    killed = subprocess.Popen(
        [sys.executable, "-m", "dran_lightning.cli", "fit", "--config",
         str(_tiny_config(tmp_path / "killed.yaml", tmp_path / "killed", kill_at=5))],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    # meanwhile, the same fit uninterrupted in this process (one thread, as the subprocess)
    reference = _tiny_config(tmp_path / "reference.yaml", tmp_path / "reference")
    uninterrupted = run_lightning_cli(["fit", "--config", str(reference)]).model.state_dict()
    # saving every 2 steps leaves the training itself unchanged
    plain = run_lightning_cli(["fit", "--config", str(reference), "--trainer.callbacks=[]",
                               "--trainer.enable_checkpointing=false"])  # fmt: skip
    for key, value in plain.model.state_dict().items():
        assert torch.equal(value, uninterrupted[key]), key
    out, _ = killed.communicate(timeout=600)
    assert killed.returncode == -signal.SIGKILL, out
    last = tmp_path / "killed" / "last.ckpt"
    assert torch.load(last, weights_only=False)["global_step"] == 4  # the step-4 checkpoint
    resumed = tmp_path / "resumed"
    run_lightning_cli(["fit", "--config", str(reference), f"--ckpt_path={last}",
                       f"--trainer.callbacks.init_args.dirpath={resumed}"])  # fmt: skip
    a = torch.load(tmp_path / "reference" / "last.ckpt", weights_only=False)
    b = torch.load(resumed / "last.ckpt", weights_only=False)
    assert a["global_step"] == b["global_step"] == 10
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
