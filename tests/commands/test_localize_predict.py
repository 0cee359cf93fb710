from pathlib import Path

import torch

from dran_lightning.commands.lightning import run_lightning_cli
from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.lists import read_poses
from dran_lightning.models import DRAN

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "localize_predict.yaml"


def test_config_parses(tmp_path):
    ckpt = str(save_dran(DRAN(width=0.125), tmp_path / "tiny.ckpt"))
    cli = run_lightning_cli(["--config", str(CONFIG), "--model.init_args.checkpoint", ckpt],
                            run=False)  # fmt: skip
    assert cli.model.options.mode == "full" and cli.model.options.num_candidates == 5
    assert cli.datamodule.batch_size == 4
    assert [type(c).__name__ for c in cli.trainer.callbacks].count("PoseWriter") == 1


def test_predict_writes_poses(tmp_path):
    from dran_lightning.world import export_scene

    paths = export_scene(tmp_path / "b", seed=2, num_db=4, queries_per_condition=1,
                             image_size=(160, 120))  # fmt: skip
    torch.manual_seed(0)
    ckpt = save_dran(DRAN(width=0.125), tmp_path / "tiny.ckpt")
    (paths.images / paths.query_names[0]).write_bytes(b"corrupt")
    out = tmp_path / "pred" / "poses.txt"
    run_lightning_cli([
        "predict", "--config", str(CONFIG),
        "--trainer.accelerator", "cpu",
        "--trainer.default_root_dir", str(tmp_path),
        "--trainer.callbacks.init_args.output", str(out),
        "--model.init_args.sfm", str(paths.sfm),
        "--model.init_args.images", str(paths.images),
        "--model.init_args.checkpoint", str(ckpt),
        "--model.init_args.database", str(tmp_path / "db.h5"),
        "--model.init_args.options.lm_iters", "2",
        "--data.init_args.queries", str(paths.queries),
        "--data.init_args.images", str(paths.images),
    ])  # fmt: skip
    poses = read_poses(out)
    assert list(poses) == list(paths.query_names[1:])
    status = (out.parent / "poses.txt.status.tsv").read_text().splitlines()
    assert [line.split("\t")[0] for line in status] == list(paths.query_names)
    assert status[0].split("\t")[1] == "failed" and "cannot decode" in status[0]
    assert not list(out.parent.glob("*.jsonl"))
