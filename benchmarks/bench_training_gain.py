"""What training buys, on held-out data: the untrained network against one or more checkpoints.

- Retrieval: recall@1 (and @5) of the global descriptor on held-out procedural places. Queries
  are the tuples' first images, the database all their other images.
- Localization: median over held-out pairs of the mean reprojection error (px) after the
  coarse-to-fine LM, from the same initial poses, on held-out procedural pairs, on the same
  pairs with photo textures and camera effects (``--photos``), and on the validation pairs of a
  COLMAP map (``--sfm MAP/sfm --images MAP/images``: its held-out images as queries, the
  split of `datamodules.colmap`).

Several checkpoints (e.g. the stages of a training run, or checkpoints every N steps) are
compared in one run, with the same samples::

    python benchmarks/bench_training_gain.py                      # the embedded checkpoint
    python benchmarks/bench_training_gain.py --checkpoint A.ckpt B.ckpt --photos \\
        --sfm outputs/maps/sacre_coeur --images ../shared/data/sacre_coeur/images
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from dran_lightning.datamodules import (
    ColmapPairsDataModule,
    SyntheticPairsDataModule,
    SyntheticRetrievalDataModule,
)

from dran_lightning.io.checkpoint import load_dran
from dran_lightning.lit import DRANLocalizationModule, DRANRetrievalModule
from dran_lightning.lit.losses import recall_at_k

DEFAULT = Path(__file__).resolve().parents[1] / "dran_lightning" / "weights" / "dran_synthetic.ckpt"


def with_weights(module_cls, model, **kwargs):
    """A LightningModule of ``model``'s architecture holding its weights (eval mode)."""
    module = module_cls(network={**model.config, **kwargs})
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
    parser.add_argument("--checkpoint", nargs="+", default=[str(DEFAULT)],
                        help="trained DRAN checkpoints")  # fmt: skip
    parser.add_argument(
        "--photos", action="store_true", help="also the pairs with photos and camera effects"
    )
    parser.add_argument("--sfm", default=None, help="also a COLMAP map's validation pairs")
    parser.add_argument("--images", default=None, help="the map's image folder (with --sfm)")
    parser.add_argument("--no-retrieval", action="store_true", help="localization only")
    parser.add_argument("--lm-iters", type=int, default=10, help="LM iterations per level")
    parser.add_argument("--val-every", type=int, default=8, help="the map's split (with --sfm)")
    parser.add_argument("--quick", action="store_true", help="fewer held-out samples")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if (args.sfm is None) != (args.images is None):
        parser.error("--sfm and --images go together")
    torch.set_num_threads(args.threads)
    models = {path: load_dran(path) for path in args.checkpoint}
    first = next(iter(models.values()))
    torch.manual_seed(args.seed)
    rows = {"untrained": type(first)(**first.config), **models}
    num_iters = args.lm_iters
    n_tuples, n_pairs = (32, 24) if args.quick else (96, 64)

    if not args.no_retrieval:
        tuples = SyntheticRetrievalDataModule(
            batch_size=4, image_size=(128, 96), num_negatives=5, val_tuples=n_tuples,
            seed=args.seed,
        )  # fmt: skip
        tuples.setup("validate")
        print(f"retrieval, {n_tuples} held-out tuples (query vs all other images):")
        for name, model in rows.items():
            module = with_weights(DRANRetrievalModule, model)
            recall = retrieval_recall(module, tuples.val_dataloader())
            print(f"  {name:>40s}  recall@1 {100 * recall[1]:5.1f} %  @5 {100 * recall[5]:5.1f} %")

    pairs = {"procedural": dict(textures="procedural")}
    if args.photos:
        pairs["photos + camera effects"] = dict(textures="photos", camera_effects=True)
    sets = {}
    for world, world_args in pairs.items():
        sets[f"{world}, {n_pairs} held-out pairs"] = SyntheticPairsDataModule(
            batch_size=4, image_size=(192, 144), max_num_points3D=256, val_pairs=n_pairs,
            seed=args.seed, **world_args,
        )  # fmt: skip
    if args.sfm:
        sets[f"COLMAP map {args.sfm}, its validation pairs"] = ColmapPairsDataModule(
            sfm=args.sfm, images=args.images, val_every=args.val_every, batch_size=2,
            val_pairs=n_pairs, seed=args.seed,
        )  # fmt: skip
    for title, datamodule in sets.items():
        datamodule.setup("validate")
        print(f"localization on {title}: median mean reprojection error (px), {num_iters} LM "
              "iterations per level:")  # fmt: skip
        for name, model in rows.items():
            module = with_weights(DRANLocalizationModule, model, num_iters=num_iters)
            err = localization_errors(module, datamodule.val_dataloader())
            print(
                f"  {name:>40s}  init {err['init']:6.2f}  refined {err['refined']:6.2f}  "
                f"(< 1 px: {100 * err['within_1px']:5.1f} %, {err['pairs']} pairs)"
            )


if __name__ == "__main__":
    main()
