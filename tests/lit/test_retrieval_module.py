import pytest
import pytorch_lightning as pl
import torch

from dran_lightning.io.checkpoint import load_dran, save_dran
from dran_lightning.lit import DRANLocalizationModule, DRANRetrievalModule

from .stub_data import StubRetrievalDataModule


def _trainer(tmp_path, **kwargs) -> pl.Trainer:
    return pl.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
        **kwargs,
    )


def test_only_encoder_and_gem_train_and_pool_gets_its_own_lr():
    module = DRANRetrievalModule(width=0.125, lr=1e-4)
    trainable = {n for n, p in module.model.named_parameters() if p.requires_grad}
    assert "extractor.embedding.pool.p" in trainable
    assert all(n.startswith(("extractor.encoder.", "extractor.embedding.")) for n in trainable)
    groups = module.configure_optimizers().param_groups
    assert groups[1]["lr"] == pytest.approx(1e-3) and groups[1]["weight_decay"] == 0.0
    with pytest.raises(ValueError, match="num_negatives >= 1"):
        DRANRetrievalModule(num_negatives=0)


def test_fast_dev_run_changes_the_encoder_not_the_decoder(tmp_path):
    torch.manual_seed(0)
    module = DRANRetrievalModule(width=0.125, lr=1e-3, head_init="conv5", num_negatives=2)
    before = {k: v.clone() for k, v in module.model.state_dict().items()}
    _trainer(tmp_path, fast_dev_run=True).fit(module, StubRetrievalDataModule())
    after = module.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert "extractor.encoder.0.0.weight" in changed
    assert "extractor.embedding.pool.p" in changed
    assert not any(k.startswith(("extractor.decoder.", "optimizer.")) for k in changed)
    # head_init="conv5": the localization head keeps following the trained conv5.
    torch.testing.assert_close(
        after["extractor.head.head.0.3.weight"], after["extractor.encoder.4.3.weight"]
    )


def test_contrastive_training_separates_places_on_a_fixed_batch():
    torch.manual_seed(0)
    module = DRANRetrievalModule(width=0.125, lr=1e-3, num_negatives=3)
    batch = next(iter(StubRetrievalDataModule(batch_size=4).train_dataloader()))
    optimizer = module.configure_optimizers()
    losses = []
    for step in range(10):
        loss = module.training_step(batch, step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_validation_reports_recall_of_held_out_places(tmp_path):
    torch.manual_seed(0)
    module = DRANRetrievalModule(width=0.125)
    metrics = _trainer(tmp_path).validate(module, StubRetrievalDataModule(), verbose=False)[0]
    assert set(metrics) == {"val/recall@1", "val/recall@5"}
    assert 0.0 <= metrics["val/recall@1"] <= metrics["val/recall@5"] <= 1.0


def test_retrieval_checkpoint_initialises_the_localization_stage(tmp_path):
    retrieval = DRANRetrievalModule(width=0.125, head_init="conv5")
    path = save_dran(retrieval.model, tmp_path / "stage1.ckpt", source="retrieval")
    assert load_dran(path).extractor.config == retrieval.model.extractor.config
    localization = DRANLocalizationModule(width=0.125, head_init="conv5", init_from=str(path))
    localization.setup("fit")
    for key, value in retrieval.model.state_dict().items():
        torch.testing.assert_close(localization.model.state_dict()[key], value)
