import pytest
import torch

from dran_lightning.io.checkpoint import load_dran, save_dran
from dran_lightning.lit import DRANLocalizationModule, DRANRetrievalModule
from dran_lightning.models import DRANConfig

from .stub_data import StubRetrievalDataModule, quiet_trainer


def test_only_encoder_and_gem_train_and_pool_gets_its_own_lr():
    module = DRANRetrievalModule(network=DRANConfig(width=0.125), lr=1e-4)
    trainable = {n for n, p in module.model.named_parameters() if p.requires_grad}
    assert "extractor.embedding.pool.p" in trainable
    assert all(n.startswith(("extractor.encoder.", "extractor.embedding.")) for n in trainable)
    groups = module.configure_optimizers().param_groups
    assert groups[1]["lr"] == pytest.approx(1e-3) and groups[1]["weight_decay"] == 0.0
    with pytest.raises(ValueError, match="num_negatives >= 1"):
        DRANRetrievalModule(num_negatives=0)


def test_fast_dev_run_changes_the_encoder_not_the_decoder(tmp_path):
    torch.manual_seed(0)
    module = DRANRetrievalModule(
        network=DRANConfig(width=0.125, head_init="conv5"), lr=1e-3, num_negatives=2
    )
    before = {k: v.clone() for k, v in module.model.state_dict().items()}
    quiet_trainer(tmp_path, fast_dev_run=True).fit(module, StubRetrievalDataModule())
    after = module.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert "extractor.encoder.0.0.weight" in changed
    assert "extractor.embedding.pool.p" in changed
    assert not any(k.startswith(("extractor.decoder.", "optimizer.")) for k in changed)
    # head_init="conv5": the localization head keeps following the trained conv5.
    torch.testing.assert_close(
        after["extractor.head.head.0.3.weight"], after["extractor.encoder.4.3.weight"]
    )


def _separation(module, batch) -> float:
    """Mean over the queries of the batch of sim(query, positive) - sim(query, hardest other
    place): positive once the places are told apart."""
    with torch.no_grad():
        descriptors = module(batch["images"])  # (B, T, D)
    query, positive, place = descriptors[:, 0], descriptors[:, 1], batch["place"]
    similarity = query @ descriptors.flatten(0, 1).T  # (B, B * T)
    other = place.flatten()[None] != place[:, :1]
    hardest = similarity.masked_fill(~other, -2.0).amax(dim=-1)
    return float(((query * positive).sum(dim=-1) - hardest).mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contrastive_training_separates_places_on_a_fixed_batch(seed):
    """What training must achieve, with margins that hold across CPU kernels (AVX2, AVX-512,
    AMX) and seeds: the trajectories differ (hard negatives are mined from the current model),
    the outcome does not."""
    torch.manual_seed(seed)
    module = DRANRetrievalModule(network=DRANConfig(width=0.125), lr=1e-3, num_negatives=3)
    batch = next(iter(StubRetrievalDataModule(batch_size=4).train_dataloader()))
    optimizer = module.configure_optimizers()
    before = _separation(module, batch)
    losses = []
    for step in range(30):
        loss = module.training_step(batch, step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.25 * losses[0], losses
    assert _separation(module, batch) > max(before, 0.0) + 0.1


def test_validation_reports_recall_of_held_out_places(tmp_path):
    torch.manual_seed(0)
    module = DRANRetrievalModule(network=DRANConfig(width=0.125))
    metrics = quiet_trainer(tmp_path).validate(module, StubRetrievalDataModule(), verbose=False)[0]
    assert set(metrics) == {"val/recall@1", "val/recall@5"}
    assert 0.0 <= metrics["val/recall@1"] <= metrics["val/recall@5"] <= 1.0


def test_retrieval_checkpoint_initialises_the_localization_stage(tmp_path):
    retrieval = DRANRetrievalModule(network=DRANConfig(width=0.125, head_init="conv5"))
    path = save_dran(retrieval.model, tmp_path / "stage1.ckpt", source="retrieval")
    assert load_dran(path).extractor.config == retrieval.model.extractor.config
    localization = DRANLocalizationModule(
        network=DRANConfig(width=0.125, head_init="conv5"), init_from=str(path)
    )
    localization.setup("fit")
    for key, value in retrieval.model.state_dict().items():
        torch.testing.assert_close(localization.model.state_dict()[key], value)


def test_export_half_precision_loads_back_as_float32(tmp_path):
    from dran_lightning.commands.export import export_checkpoint

    torch.manual_seed(0)
    module = DRANRetrievalModule(network=DRANConfig(width=0.125, head_init="conv5"))
    trainer = quiet_trainer(tmp_path, max_steps=1, enable_checkpointing=True, limit_val_batches=0)
    trainer.fit(module, StubRetrievalDataModule())
    lightning_ckpt = tmp_path / "stage1.ckpt"
    trainer.save_checkpoint(lightning_ckpt)
    full = export_checkpoint(lightning_ckpt, tmp_path / "full.ckpt")
    half = export_checkpoint(lightning_ckpt, tmp_path / "half.ckpt", half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded = DRANLocalizationModule.load_from_checkpoint(half, map_location="cpu")
    weight = loaded.model.extractor.encoder[1][1].weight
    assert weight.dtype == torch.float32
    torch.testing.assert_close(
        weight, module.model.extractor.encoder[1][1].weight, atol=1e-3, rtol=1e-3
    )
