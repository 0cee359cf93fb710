"""What the synthetic training buys, on held-out procedural scenes (validation split).

- Retrieval: recall@1 (and @5) of the global descriptor on held-out places, trained network vs
  the untrained (randomly initialised) one, and optionally vs the network before its retrieval
  stage (``--before-retrieval``: the localization-stage checkpoint). Queries are the tuples'
  first images, the database all their other images.
- Localization: median over held-out pairs of the mean reprojection error (px) after the
  coarse-to-fine LM, from the same initial poses, for the trained network vs the untrained one.

    python benchmarks/bench_training_gain.py                      # the embedded checkpoint
    python benchmarks/bench_training_gain.py --checkpoint X.ckpt --before-retrieval Y.ckpt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from dran_lightning.datamodules import SyntheticPairsDataModule, SyntheticRetrievalDataModule

from dran_lightning.io.checkpoint import load_dran
from dran_lightning.lit import DRANLocalizationModule, DRANRetrievalModule
from dran_lightning.lit.losses import recall_at_k

DEFAULT = Path(__file__).resolve().parents[1] / "dran_lightning" / "weights" / "dran_synthetic.ckpt"


def with_weights(module_cls, model, **kwargs):
    """A LightningModule of ``model``'s architecture holding its weights (eval mode)."""
    module = module_cls(**{**model.extractor.config, **kwargs})
    module.model.load_state_dict(model.state_dict())
    return module.eval()


@torch.no_grad()
def retrieval_recall(module: DRANRetrievalModule, loader) -> dict[int, float]:
    queries, query_place, database, db_place = [], [], [], []
    for batch in loader:
        descriptors = module(batch["images"])
        queries.append(descriptors[:, 0])
        query_place.append(batch["place"][:, 0])
        database.append(descriptors[:, 1:].flatten(0, 1))
        db_place.append(batch["place"][:, 1:].flatten())
    q, qp, db, dp = map(torch.cat, (queries, query_place, database, db_place))
    return {k: float(recall_at_k(q, db, qp, dp, k)) for k in (1, 5)}


@torch.no_grad()
def localization_errors(module: DRANLocalizationModule, loader) -> dict[str, float]:
    init, final = [], []
    for batch in loader:
        _, loss, _ = module(batch)
        keep = ~loss.too_few
        init.append(loss.px_init[keep])
        final.append(loss.px[keep, -1])
    init, final = torch.cat(init), torch.cat(final)
    return {
        "init": float(init.median()),
        "refined": float(final.median()),
        "pairs": len(final),
        "within_1px": float((final < 1.0).float().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(DEFAULT), help="trained DRAN checkpoint")
    parser.add_argument("--before-retrieval", default=None, help="checkpoint before retrieval")
    parser.add_argument("--quick", action="store_true", help="fewer held-out samples")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    trained = load_dran(args.checkpoint)
    config = trained.extractor.config
    torch.manual_seed(args.seed)
    random = type(trained)(**trained.config)
    n_tuples, n_pairs = (32, 24) if args.quick else (96, 64)

    tuples = SyntheticRetrievalDataModule(
        batch_size=4, image_size=(128, 96), num_negatives=5, val_tuples=n_tuples, seed=args.seed
    )
    tuples.setup("validate")
    print(f"retrieval, {n_tuples} held-out tuples (query vs all other images), width "
          f"{config['width']}:")  # fmt: skip
    rows = [("untrained", random), ("trained", trained)]
    if args.before_retrieval:
        rows.insert(1, ("before", load_dran(args.before_retrieval)))
    for name, model in rows:
        recall = retrieval_recall(with_weights(DRANRetrievalModule, model), tuples.val_dataloader())
        print(f"  {name:10s} recall@1 {100 * recall[1]:5.1f} %  recall@5 {100 * recall[5]:5.1f} %")

    pairs = SyntheticPairsDataModule(
        batch_size=4, image_size=(192, 144), max_num_points3D=256, val_pairs=n_pairs,
        seed=args.seed,
    )  # fmt: skip
    pairs.setup("validate")
    print(f"localization, {n_pairs} held-out pairs, median mean reprojection error (px):")
    for name, model in (("untrained", random), ("trained", trained)):
        module = with_weights(DRANLocalizationModule, model, num_iters=trained.num_iters)
        err = localization_errors(module, pairs.val_dataloader())
        print(
            f"  {name:10s} init {err['init']:7.2f}  refined {err['refined']:7.2f}  "
            f"(< 1 px: {100 * err['within_1px']:5.1f} %, {err['pairs']} pairs)"
        )


if __name__ == "__main__":
    main()
