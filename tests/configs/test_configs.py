"""Every config in configs/ parses; ours instantiate; the synthetic ones fit through the CLI."""

import os
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from pytorch_lightning.callbacks import ModelCheckpoint
from pytorch_lightning.cli import LightningCLI

from dran_lightning import hardware
from dran_lightning.cli import main as dran_main
from dran_lightning.commands.lightning import CLI_KWARGS, run_lightning_cli
from dran_lightning.io.checkpoint import DEFAULT_CHECKPOINT
from dran_lightning.lit import DRANLocalizationModule, DRANRetrievalModule
from dran_lightning.localization.options import checkpoint_options
from dran_lightning.models import DRANConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
OURS = {
    "dran_megadepth.yaml": DRANLocalizationModule,
    "dran_cmu.yaml": DRANLocalizationModule,
    "synthetic_localization.yaml": DRANLocalizationModule,
    "synthetic_retrieval.yaml": DRANRetrievalModule,
    "photos_localization.yaml": DRANLocalizationModule,
    "synthetic_continuation.yaml": DRANLocalizationModule,
}
LAST_EVERY = {"synthetic_localization.yaml": 50, "synthetic_retrieval.yaml": 100,
              "photos_localization.yaml": 50, "synthetic_continuation.yaml": 50,
              "dran_megadepth.yaml": 250,
              "dran_cmu.yaml": 250}  # fmt: skip
TINY = {
    "synthetic_retrieval.yaml": [
        "--model.init_args.init_from=null",
        "--data.init_args.image_size=[64, 48]",
        "--data.init_args.num_negatives=2",
        "--model.init_args.num_negatives=2",
        "--data.init_args.batch_size=2",
        "--data.init_args.num_workers=0",
    ],
    "synthetic_localization.yaml": [
        "--model.init_args.init_from=null",
        "--model.init_args.network.num_iters=2",
        "--data.init_args.image_size=[96, 64]",
        "--data.init_args.max_num_points3D=64",
        "--data.init_args.batch_size=1",
        "--data.init_args.num_workers=0",
    ],
}
# stage 3 of the real recipe: the same tiny network on the photo-textured world
TINY["photos_localization.yaml"] = TINY["synthetic_localization.yaml"]
# stage 3 of the photos recipe: the same tiny network on the procedural world, from random weights
TINY["synthetic_continuation.yaml"] = TINY["synthetic_localization.yaml"]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class _ParseOnly(LightningCLI):
    """Resolves every class_path and checks init_args against the signatures, builds nothing."""

    def instantiate_classes(self) -> None:
        pass


def test_every_config_file_parses():
    files = sorted(CONFIGS.glob("*.yaml"))
    assert {f.name for f in files} >= set(OURS)
    for path in files:
        from pytorch_lightning import LightningDataModule, LightningModule

        cli = _ParseOnly(LightningModule, LightningDataModule, args=["--config", str(path)],
                         run=False, **CLI_KWARGS)  # fmt: skip
        assert cli.config["model"]["class_path"], path.name


@pytest.mark.parametrize("name", sorted(OURS))
def test_our_configs_instantiate(name, tmp_path):
    cli = run_lightning_cli(
        ["--config", str(CONFIGS / name), f"--trainer.default_root_dir={tmp_path}",
         f"--trainer.logger.init_args.save_dir={tmp_path}"],
        run=False,
    )  # fmt: skip
    assert type(cli.model) is OURS[name]
    assert cli.trainer.gradient_clip_val == 1.0
    assert cli.trainer.gradient_clip_algorithm == "value"
    # last.ckpt every N steps, so that a killed fit resumes (tests/configs/test_resume.py)
    checkpoints = [c for c in cli.trainer.callbacks if isinstance(c, ModelCheckpoint)]
    (last,) = [c for c in checkpoints if c.save_last]
    assert last._every_n_train_steps == LAST_EVERY[name]
    assert cli.trainer.max_steps % LAST_EVERY[name] == 0  # the final weights are in it too
    if name.startswith("dran_"):  # the paper configs keep their best checkpoint by val/loss
        best = [(c.monitor, c.mode) for c in checkpoints if not c.save_last]
        assert best == [("val/loss", "min")]


def test_paper_configs_hold_the_paper_set_up():
    megadepth = run_lightning_cli(["--config", str(CONFIGS / "dran_megadepth.yaml")], run=False)
    cmu = run_lightning_cli(["--config", str(CONFIGS / "dran_cmu.yaml")], run=False)
    assert (megadepth.model.hparams.lr, cmu.model.hparams.lr) == (5e-6, 1e-5)
    assert (megadepth.model.model.pad, cmu.model.model.pad) == (2, 3)
    assert megadepth.model.model.num_iters == cmu.model.model.num_iters == 15
    assert (megadepth.trainer.max_steps, cmu.trainer.max_steps) == (20000, 40000)
    assert (megadepth.datamodule.hparams.batch_size, cmu.datamodule.hparams.batch_size) == (6, 3)
    assert megadepth.model.hparams.network["width"] == cmu.model.hparams.network["width"] == 1.0


def test_print_config_through_the_dran_command(capsys):
    with pytest.raises(SystemExit) as exit_info:
        dran_main(["fit", "--config", str(CONFIGS / "synthetic_retrieval.yaml"), "--print_config"])
    assert exit_info.value.code in (0, None)
    printed = capsys.readouterr().out
    assert "class_path: dran_lightning.lit.DRANRetrievalModule" in printed
    assert "class_path: dran_lightning.datamodules.SyntheticRetrievalDataModule" in printed


@pytest.mark.parametrize("name", sorted(TINY))
def test_synthetic_config_fast_dev_run_through_the_cli(name, tmp_path, monkeypatch):
    allocator = []  # a run sets up the allocator as the Localizer does
    monkeypatch.setattr(hardware, "retain_freed_memory", lambda: allocator.append(True))
    torch.manual_seed(0)
    cli = run_lightning_cli(
        ["fit", "--config", str(CONFIGS / name), "--trainer.fast_dev_run=true",
         "--model.init_args.network.width=0.125", f"--trainer.default_root_dir={tmp_path}",
         f"--trainer.logger.init_args.save_dir={tmp_path}", *TINY[name]],
    )  # fmt: skip
    assert cli.trainer.state.finished
    assert cli.trainer.global_step == 1
    assert allocator == [True]
    assert torch.isfinite(cli.trainer.callback_metrics["train/loss"])


@pytest.mark.parametrize("name", ["synthetic_localization.yaml", "photos_localization.yaml"])
def test_a_short_synthetic_fit_is_reproducible(name, tmp_path):
    """The training script's claim on a short run: the same config gives the same weights, bit
    for bit (seed_everything, a seeded procedural or photo-textured dataset, one thread)."""

    def fit(folder):
        cli = run_lightning_cli(
            ["fit", "--config", str(CONFIGS / name),
             "--trainer.max_steps=3", "--trainer.limit_val_batches=0",
             "--model.init_args.network.width=0.125", f"--trainer.default_root_dir={folder}",
             f"--trainer.logger.init_args.save_dir={folder}",
             "--trainer.callbacks=[]", "--trainer.enable_checkpointing=false", *TINY[name]],
        )  # fmt: skip
        assert cli.trainer.global_step == 3
        return cli.model.state_dict()

    first, second = fit(tmp_path / "a"), fit(tmp_path / "b")
    assert first.keys() == second.keys()
    changed = [k for k in first if not torch.equal(first[k], second[k])]
    assert not changed, changed[:5]
    initial = DRANLocalizationModule(network=DRANConfig(width=0.125)).state_dict()
    assert any(not torch.equal(first[k], initial[k]) for k in first if "decoder" in k)


def _described(script: Path, **variables: str) -> list[str]:
    """The description, the checkpoint path and the localizer options the training script gives
    a recipe (``DESCRIBE=1``: nothing is trained)."""
    env = {**os.environ, **variables, "DESCRIBE": "1"}
    recipe_variables = ("RECIPE", "PHOTO_FRACTION", "LOCALIZATION_STEPS", "SEED", "OUTPUT",
                        "RUN_DIR", "RETRIEVAL_WORLD", "MAP_STEPS", "MAP",
                        "CONTINUATION_STEPS")  # fmt: skip
    for name in recipe_variables:
        if name not in variables:
            env.pop(name, None)
    done = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def test_the_shipped_checkpoint_records_its_recipe():
    """The embedded weights name the recipe that made them (the description the training script's
    default recipe gives its export, which writes the weights file) and stay a few MB: a
    width-0.25 network stored as float16. The stages a recipe's export records name the configs
    the script runs, in order. Another recipe, or the default one with other values, writes
    elsewhere."""
    raw = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    source = raw["dran_lightning"]["source"]
    assert raw["hyper_parameters"]["source"] == source
    path = CONFIGS.parent / "scripts" / "train_default_weights.sh"
    description, output, options = _described(path)
    assert [description, output] == [source, str(DEFAULT_CHECKPOINT)]
    # the localizer options the script records, read back as the localizer reads them
    assert yaml.safe_load(options) == checkpoint_options() == {"lm_damping": 0.0, "lm_iters": 50}
    others = (
        {"RECIPE": "procedural"},
        {"PHOTO_FRACTION": "0.75"},
        {"SEED": "1"},
        {"MAP_STEPS": "9"},
        {"CONTINUATION_STEPS": "0"},
    )
    for other in others:
        description, output, _ = _described(path, **other)
        assert description != source and Path(output) != DEFAULT_CHECKPOINT, other
    script = path.read_text()
    assert raw["hyper_parameters"]["network"]["width"] == 0.25
    tensors = [t for t in raw["state_dict"].values() if t.is_floating_point()]
    assert {t.dtype for t in tensors} == {torch.float16}
    assert DEFAULT_CHECKPOINT.stat().st_size < 5e6
    for stage in raw["hyper_parameters"].get("training", []):
        assert Path(stage["checkpoint"]).parts[-3] in script, stage["checkpoint"]
        assert stage["steps"] > 0
