import pytest
import torch
from pytorch_lightning.callbacks import Callback, ModelCheckpoint

from dran_lightning.io.checkpoint import save_dran
from dran_lightning.lit import DRANLocalizationModule
from dran_lightning.models import DRAN, DRANConfig

from .stub_data import StubPairsDataModule, quiet_trainer

SMALL = {"network": DRANConfig(width=0.125, num_iters=3), "lr": 1e-3}


def test_freezing_and_damping_learning_rate():
    module = DRANLocalizationModule(network=DRANConfig(width=0.125), lr=2e-5)
    trainable = {n for n, p in module.model.named_parameters() if p.requires_grad}
    assert not any(n.startswith("extractor.encoder.") for n in trainable)
    assert "extractor.embedding.pool.p" not in trainable
    for prefix in ("head.", "decoder.", "adaptation.", "uncertainty."):
        assert any(n.startswith("extractor." + prefix) for n in trainable), prefix
    assert {f"optimizer.{i}.dampingnet.const" for i in range(3)} <= trainable
    groups = module.configure_optimizers().param_groups
    assert [g["lr"] for g in groups] == [2e-5, pytest.approx(2e-3)]
    assert sum(len(g["params"]) for g in groups) == len(trainable)
    assert len(groups[1]["params"]) == 3


def test_fast_dev_run_trains_only_the_localization_branch(tmp_path):
    torch.manual_seed(0)
    module = DRANLocalizationModule(**SMALL)
    before = {k: v.clone() for k, v in module.model.state_dict().items()}
    quiet_trainer(tmp_path, fast_dev_run=True).fit(module, StubPairsDataModule())
    after = module.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert not any(k.startswith("extractor.encoder.") for k in changed)
    assert "extractor.embedding.pool.p" not in changed
    assert "extractor.decoder.0.layers.0.weight" in changed
    assert "optimizer.1.dampingnet.const" in changed
    # BatchNorm trains in train mode: its running statistics moved.
    assert "extractor.decoder.3.layers.1.running_mean" in changed


class _GradientRecorder(Callback):
    """The Adam state after the first step holds (1 - beta1) * the gradient actually used."""

    def on_train_end(self, trainer, pl_module):
        state = trainer.optimizers[0].state
        self.used = max(s["exp_avg"].abs().max().item() for s in state.values()) / 0.1


@pytest.mark.parametrize("clip", [None, 1e-5])
def test_gradient_clipping_happens_before_the_step(tmp_path, clip):
    torch.manual_seed(0)
    recorder = _GradientRecorder()
    trainer = quiet_trainer(
        tmp_path,
        max_steps=1,
        gradient_clip_val=clip,
        gradient_clip_algorithm="value",
        callbacks=[recorder],
        limit_val_batches=0,
    )
    trainer.fit(DRANLocalizationModule(**SMALL), StubPairsDataModule())
    if clip is None:
        assert recorder.used > 1e-3
    else:
        assert recorder.used == pytest.approx(clip, rel=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_training_lowers_the_loss_on_a_fixed_batch(seed):
    """Margins that hold across CPU kernels and seeds (the trajectories differ by rounding and
    are not monotonic): the last losses well below the first."""
    torch.manual_seed(seed)
    module = DRANLocalizationModule(network=DRANConfig(width=0.125, num_iters=3), lr=3e-3)
    batch = next(iter(StubPairsDataModule(size=80).train_dataloader()))
    optimizer = module.configure_optimizers()
    losses = []
    for _ in range(12):
        _, loss, _ = module(batch)
        optimizer.zero_grad()
        loss.total.mean().backward()
        optimizer.step()
        losses.append(loss.total.mean().item())
    assert sum(losses[-3:]) / 3 < 0.8 * losses[0], losses


def test_validation_logs_stable_names_medians_and_recall(tmp_path):
    torch.manual_seed(0)
    module = DRANLocalizationModule(**SMALL)
    metrics = quiet_trainer(tmp_path).validate(module, StubPairsDataModule(), verbose=False)[0]
    for key in (
        "val/loss",
        "val/reproj_px",
        "val/reproj_px/init",
        "val/R_error/level1",
        "val/t_error/init",
        "val/median/reproj_px",
        "val/median/R_error",
        "val/recall/2deg_0.05",
    ):
        assert key in metrics, key
    assert metrics["val/R_error/init"] > 0
    assert 0.0 <= metrics["val/recall/2deg_0.05"] <= 1.0


def test_load_from_checkpoint_reads_save_dran_files(tmp_path):
    module = DRANLocalizationModule(
        network=DRANConfig(width=0.125, head_init="conv5", num_iters=4, pad=3)
    )
    path = save_dran(module.model, tmp_path / "dran.ckpt", source="test")
    loaded = DRANLocalizationModule.load_from_checkpoint(path, map_location="cpu")
    assert loaded.hparams.network["width"] == 0.125 and loaded.model.pad == 3
    for key, value in module.model.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[key], value)


def test_init_from_loads_weights_at_fit_start(tmp_path):
    source = DRANLocalizationModule(network=DRANConfig(width=0.125))
    path = save_dran(source.model, tmp_path / "init.ckpt")
    module = DRANLocalizationModule(network=DRANConfig(width=0.125), init_from=str(path))
    module.setup("fit")
    torch.testing.assert_close(
        module.model.extractor.encoder[2][1].weight, source.model.extractor.encoder[2][1].weight
    )
    wrong = DRANLocalizationModule(network=DRANConfig(width=0.25), init_from=str(path))
    with pytest.raises(ValueError, match="holds a network"):
        wrong.setup("fit")


class _Interrupt(Callback):
    def __init__(self, at_step: int):
        self.at_step = at_step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == self.at_step:
            raise KeyboardInterrupt


def test_interrupted_fit_resumes_where_it_stopped(tmp_path):
    data = {"train_length": 8, "val_length": 2}

    def run(root, max_steps, callbacks=(), ckpt_path=None):
        torch.manual_seed(0)
        module = DRANLocalizationModule(**SMALL)
        checkpoint = ModelCheckpoint(dirpath=root, save_last=True, every_n_train_steps=1)
        trainer = quiet_trainer(
            root,
            max_steps=max_steps,
            callbacks=[*callbacks, checkpoint],
            enable_checkpointing=True,
            limit_val_batches=0,
        )
        trainer.fit(module, StubPairsDataModule(**data), ckpt_path=ckpt_path)
        return trainer, module

    reference, full = run(tmp_path / "full", max_steps=6)
    # Lightning shuts down gracefully on Ctrl-C, then exits with status 1.
    with pytest.raises(SystemExit):
        run(tmp_path / "resume", max_steps=6, callbacks=[_Interrupt(at_step=5)])
    last = tmp_path / "resume" / "last.ckpt"
    assert torch.load(last, weights_only=True)["global_step"] == 4
    resumed, module = run(tmp_path / "resume", max_steps=6, ckpt_path=last)
    assert resumed.global_step == reference.global_step == 6
    assert resumed.current_epoch == reference.current_epoch
    step = [s["step"] for s in resumed.optimizers[0].state.values()]
    assert all(int(s) == 6 for s in step)
    for key, value in full.model.state_dict().items():
        torch.testing.assert_close(module.model.state_dict()[key], value, msg=key)


def test_matching_loss_trains_the_encoder_when_unfrozen():
    torch.manual_seed(0)
    trainable = r"^extractor\.(encoder\.[0-3]|head|decoder|adaptation|uncertainty)\.|^optimizer\."
    module = DRANLocalizationModule(
        network=DRANConfig(width=0.125, num_iters=2), lr=3e-3, match_weight=1.0, trainable=trainable
    )
    assert module.model.extractor.encoder[0][0].weight.requires_grad
    assert not module.model.extractor.encoder[4][1].weight.requires_grad
    batch = next(iter(StubPairsDataModule(size=80).train_dataloader()))
    optimizer = module.configure_optimizers()
    losses = []
    for step in range(8):
        total = module.training_step(batch, step)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        _, _, frames = module(batch)
        losses.append(frames["matching"].loss.mean().item())
    assert losses[-1] < 0.8 * losses[0], losses
    with pytest.raises(ValueError, match="match_weight >= 0"):
        DRANLocalizationModule(match_weight=-1.0)


def test_a_fit_from_a_checkpoint_keeps_the_localizer_options_it_records(tmp_path):
    from dran_lightning.io.checkpoint import load_dran
    from dran_lightning.localization.options import checkpoint_options

    recorded = {"lm_damping": 0.0, "lm_iters": 50}
    start = save_dran(DRAN(width=0.125), tmp_path / "start.ckpt", localizer_options=recorded)
    module = DRANLocalizationModule(**{**SMALL, "init_from": str(start)})
    checkpoint = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    trainer = quiet_trainer(tmp_path, max_steps=1, callbacks=[checkpoint],
                            enable_checkpointing=True, limit_val_batches=0)  # fmt: skip
    trainer.fit(module, StubPairsDataModule(train_length=2, val_length=1))
    last = tmp_path / "last.ckpt"
    assert (
        checkpoint_options(last) == recorded and load_dran(last).extractor.config["width"] == 0.125
    )
    resumed = DRANLocalizationModule.load_from_checkpoint(last, map_location="cpu")
    assert resumed.localizer_options == recorded
    plain = DRANLocalizationModule(**SMALL)
    trainer = quiet_trainer(tmp_path / "plain", max_steps=1, limit_val_batches=0)
    trainer.fit(plain, StubPairsDataModule(train_length=2, val_length=1))
    trainer.save_checkpoint(tmp_path / "plain.ckpt")
    assert checkpoint_options(tmp_path / "plain.ckpt") == {}
