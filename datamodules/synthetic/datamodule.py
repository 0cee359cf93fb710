"""LightningDataModules of the procedural world: two-view pairs and retrieval tuples."""

from __future__ import annotations

from dran_lightning.world.trajectory import QueryPerturbation

from ..base import EpochDataModule
from .datasets import SyntheticPairs, SyntheticTuples, TextureSource, WorldConfig


def _world(h) -> WorldConfig:
    """The `WorldConfig` of a datamodule's hyperparameters."""
    return WorldConfig(
        scene_kinds=tuple(h.scene_kinds),
        num_scenes=h.num_scenes,
        image_size=(int(h.image_size[0]), int(h.image_size[1])),
        fov_deg=h.fov_deg,
        conditions=tuple(h.conditions),
        reference_conditions=tuple(h.get("reference_conditions", ("day",))),
        jitter=h.jitter,
        supersample=h.supersample,
        perturbation=QueryPerturbation(lateral=(0.0, h.max_lateral)),
        textures=h.textures,
        photo_fraction=h.photo_fraction,
        photo_root=h.photo_root,
        camera_effects=h.camera_effects,
    )


class SyntheticPairsDataModule(EpochDataModule):
    """Two-view pairs rendered on the fly from the procedural world (batch keys: see
    `datamodules.sampling`). Training and validation scenes are disjoint.

    Args:
        batch_size, num_workers, augment, augment_strength, seed: see `EpochDataModule`.
        image_size: (width, height) of the renders (small for CPU training).
        scene_kinds: scene types ("street", "courtyard", "room") cycled over the items.
        num_scenes: scene seeds per split and type.
        conditions: appearance conditions drawn for the queries.
        reference_conditions: appearance conditions drawn for the references.
        jitter: random per-view variation of the conditions (sun, exposure, tint).
        supersample: shading samples per pixel and axis (anti-aliasing at supersample**2 cost).
        fov_deg: horizontal field of view.
        max_lateral: largest sideways offset of a query from its reference's path (m).
        train_pairs, val_pairs: items per epoch.
        max_num_points3D: reference points per pair.
        min_overlap, max_overlap: accepted overlap range (fraction of reference pixels seen).
        init_pose: initial-pose interval of docs/reference.md §6.6, or None for the identity.
        textures: "procedural" or "photos": about ``photo_fraction`` of the surfaces textured
            with real photographs (`dran_lightning.world.photos`), from ``photo_root`` (a
            folder of image sets such as the staged ``../shared/data``; None: scikit-image's
            bundled photos only, with a warning).
        camera_effects: real-camera variation of every view (exposure, white balance, ISO noise,
            defocus, vignetting, JPEG; `appearance.photographic`).
    """

    def __init__(
        self,
        batch_size: int = 4,
        num_workers: int = 0,
        image_size: tuple[int, int] = (192, 192),
        scene_kinds: tuple[str, ...] = ("street", "courtyard", "room"),
        num_scenes: int = 16,
        conditions: tuple[str, ...] = ("day", "overcast", "dusk", "night", "winter", "autumn"),
        reference_conditions: tuple[str, ...] = ("day",),
        jitter: bool = True,
        supersample: int = 1,
        fov_deg: float = 70.0,
        max_lateral: float = 1.5,
        train_pairs: int = 512,
        val_pairs: int = 64,
        max_num_points3D: int = 256,
        min_overlap: float = 0.3,
        max_overlap: float = 1.0,
        init_pose: tuple[float, float] | None = (0.75, 1.0),
        textures: TextureSource = "procedural",
        photo_fraction: float = 0.75,
        photo_root: str | None = None,
        camera_effects: bool = False,
        augment: bool = False,
        augment_strength: float = 1.0,
        seed: int = 0,
    ):
        super().__init__(batch_size, num_workers, augment, augment_strength, seed)
        self.save_hyperparameters()

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        world = _world(h)
        common = dict(
            seed=h.seed,
            max_num_points3D=h.max_num_points3D,
            min_overlap=h.min_overlap,
            max_overlap=h.max_overlap,
            init_pose=h.init_pose,
        )
        self.datasets = {
            "train": SyntheticPairs(world, h.train_pairs, "train", **common),
            "val": SyntheticPairs(world, h.val_pairs, "val", **common),
        }


class SyntheticRetrievalDataModule(EpochDataModule):
    """Retrieval tuples ``{"images": (B, 2 + num_negatives, 3, H, W), "place": (B, 2 +
    num_negatives)}`` (index 0 the query, 1 the positive, the rest negatives) from the procedural
    world. Arguments as `SyntheticPairsDataModule`, plus ``num_negatives``,
    ``min_negative_distance`` (m along the path for negatives from the query's own scene) and the
    overlap limits of positives and same-scene negatives (see `SyntheticTuples`) and the texture
    and camera options."""

    augment_key = ("images",)

    def __init__(
        self,
        batch_size: int = 4,
        num_workers: int = 0,
        image_size: tuple[int, int] = (160, 160),
        scene_kinds: tuple[str, ...] = ("street", "courtyard", "room"),
        num_scenes: int = 16,
        conditions: tuple[str, ...] = ("day", "overcast", "dusk", "night", "winter", "autumn"),
        jitter: bool = True,
        supersample: int = 1,
        fov_deg: float = 70.0,
        max_lateral: float = 1.5,
        train_tuples: int = 512,
        val_tuples: int = 64,
        num_negatives: int = 3,
        min_negative_distance: float = 12.0,
        min_positive_overlap: float = 0.3,
        max_negative_overlap: float = 0.05,
        textures: TextureSource = "procedural",
        photo_fraction: float = 0.75,
        photo_root: str | None = None,
        camera_effects: bool = False,
        augment: bool = False,
        augment_strength: float = 1.0,
        seed: int = 0,
    ):
        super().__init__(batch_size, num_workers, augment, augment_strength, seed)
        self.save_hyperparameters()

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        world = _world(h)
        common = dict(
            seed=h.seed,
            num_negatives=h.num_negatives,
            min_negative_distance=h.min_negative_distance,
            min_positive_overlap=h.min_positive_overlap,
            max_negative_overlap=h.max_negative_overlap,
        )
        self.datasets = {
            "train": SyntheticTuples(world, h.train_tuples, "train", **common),
            "val": SyntheticTuples(world, h.val_tuples, "val", **common),
        }
