"""On-the-fly training data from the procedural world: two-view pairs and retrieval tuples.

Every item is rendered from a generator seeded by ``(seed, split, epoch, index)``, so the same
seed gives the same samples in the main process and in any DataLoader worker, and each epoch (see
`EpochSampler`) draws new ones. Training and validation use disjoint scene seeds (other places).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from dran_lightning.geometry import Camera
from dran_lightning.world.appearance import appearance, photographic
from dran_lightning.world.photos import assign_photos, photo_bank
from dran_lightning.world.pinhole import lift, project
from dran_lightning.world.render import RenderedView, camera_pose, pinhole_K, raycast, render
from dran_lightning.world.scene import Scene, make_scene
from dran_lightning.world.trajectory import QueryPerturbation, path_frame, path_length, query_pose

from ..sampling import PreparedView, initial_pose, pair_sample

_SPLIT_SEEDS = {"train": 0, "val": 1_000_003, "test": 2_000_003}
TextureSource = Literal["procedural", "photos"]


@dataclass(frozen=True)
class WorldConfig:
    """What the procedural world samples.

    scene_kinds: scene types cycled over the items; num_scenes: distinct scene seeds per split and
    kind; image_size: (width, height) of the renders; fov_deg: horizontal field of view;
    conditions: appearance conditions of the queries; reference_conditions: of the references;
    jitter: random per-view variation of the conditions (sun direction, exposure, tint);
    supersample: shading samples per pixel and axis (anti-aliasing, see `render`);
    perturbation: offsets of a query from its reference's path position;
    textures: "procedural" (the materials of `textures`) or "photos" (about ``photo_fraction`` of
    the surfaces textured with real photographs, see `photos`; ``photo_root``: a folder of image
    sets such as the staged ``../shared/data``, None = scikit-image's photos only);
    camera_effects: every view also gets the variation of real cameras
    (`appearance.photographic`: exposure, white balance, ISO noise, defocus, vignetting, JPEG).
    """

    scene_kinds: tuple[str, ...] = ("street", "courtyard", "room")
    num_scenes: int = 16
    image_size: tuple[int, int] = (192, 192)
    fov_deg: float = 70.0
    conditions: tuple[str, ...] = ("day", "overcast", "dusk", "night", "winter", "autumn")
    reference_conditions: tuple[str, ...] = ("day",)
    jitter: bool = True
    supersample: int = 1
    perturbation: QueryPerturbation = field(default_factory=lambda: QueryPerturbation((0.0, 1.5)))
    textures: TextureSource = "procedural"
    photo_fraction: float = 0.75
    photo_root: str | None = None
    camera_effects: bool = False


@lru_cache(maxsize=64)
def _scene(kind: str, seed: int, textures: str, photo_fraction: float, photo_root) -> Scene:
    scene = make_scene(kind, seed)
    if textures == "photos":
        scene = assign_photos(scene, photo_bank(photo_root), photo_fraction)
    return scene


class _WorldDataset(Dataset):
    def __init__(self, config: WorldConfig, length: int, split: str, seed: int):
        if split not in _SPLIT_SEEDS:
            raise ValueError(f"split must be one of {sorted(_SPLIT_SEEDS)}, got {split!r}")
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        for name in config.conditions + config.reference_conditions:
            appearance(name)
        if config.textures not in ("procedural", "photos"):
            raise ValueError(f"textures must be 'procedural' or 'photos', got {config.textures!r}")
        if not 0 <= config.photo_fraction <= 1:
            raise ValueError(f"photo_fraction must be in [0, 1], got {config.photo_fraction}")
        self.config, self.length, self.split, self.seed = config, length, split, seed
        self.K = pinhole_K(*config.image_size, config.fov_deg)
        self.camera = Camera.from_K(self.K, *config.image_size, model="PINHOLE")

    def __len__(self) -> int:
        return self.length

    def _rng(self, index: int) -> tuple[np.random.Generator, int]:
        epoch, i = divmod(int(index), self.length)
        return np.random.default_rng([self.seed, _SPLIT_SEEDS[self.split], epoch, i]), i

    def _pick_scene(self, i: int, rng: np.random.Generator) -> tuple[str, int, Scene]:
        kind = self.config.scene_kinds[i % len(self.config.scene_kinds)]
        scene_seed = _SPLIT_SEEDS[self.split] + int(rng.integers(self.config.num_scenes))
        return kind, scene_seed, self.scene(kind, scene_seed)

    def scene(self, kind: str, seed: int) -> Scene:
        """The scene ``kind`` of ``seed`` with this world's textures (cached per process)."""
        c = self.config
        return _scene(kind, seed, c.textures, c.photo_fraction, c.photo_root)

    def _render(self, scene: Scene, T: np.ndarray, condition: str, rng) -> RenderedView:
        look = appearance(condition, rng if self.config.jitter else None)
        if self.config.camera_effects:
            look = photographic(look, rng)
        noise_seed = int(rng.integers(2**31))
        size, supersample = self.config.image_size, self.config.supersample
        return render(scene, T, self.K, size, look, noise_seed, supersample)

    def _view(self, view: RenderedView) -> PreparedView:
        return PreparedView(view.image, self.camera, view.cam_from_world)


def _ref_pose(scene: Scene, rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """A reference (db-like) pose at a random path position: (T (4, 4), arc length, yaw offset)."""
    s = rng.uniform(0.0, path_length(scene))
    point, heading = path_frame(scene, s)
    offset = float(rng.choice(scene.yaw_offsets_deg))
    T = camera_pose(point, heading + offset + rng.uniform(-8, 8), rng.uniform(-3, 3))
    return T, s, offset


@dataclass(frozen=True)
class ViewGeometry:
    """The geometry of a view without its image: ``depth (H, W)``, ``K (3, 3)``,
    ``cam_from_world (4, 4)`` (a `RenderedView` has the same fields)."""

    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


def overlap(
    ref: ViewGeometry | RenderedView, query: ViewGeometry | RenderedView, stride: int = 6
) -> float:
    """Fraction of the reference's surface pixels (on a grid) visible in the query."""
    ys, xs = np.mgrid[0 : ref.depth.shape[0] : stride, 0 : ref.depth.shape[1] : stride]
    z = ref.depth[ys, xs]
    ok = z > 0
    if not ok.any():
        return 0.0
    p = lift(ref.K, np.stack([xs[ok], ys[ok]], 1), z[ok])
    T = query.cam_from_world @ np.linalg.inv(ref.cam_from_world)
    p = p @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = project(query.K, p)
    height, width = query.depth.shape
    r = np.round(np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(int)
    inside = (
        (p[:, 2] > 0.05) & (r[:, 0] >= 0) & (r[:, 1] >= 0) & (r[:, 0] < width) & (r[:, 1] < height)
    )
    depth = query.depth[r[inside, 1], r[inside, 0]]
    visible = np.abs(depth - p[inside, 2]) < 0.02 * p[inside, 2] + 0.02
    return float(visible.sum() / ok.sum())


def textured_points(view: RenderedView, num: int, rng: np.random.Generator) -> np.ndarray:
    """``num`` points (num, 3) in the view's camera frame, lifted from its depth at pixels whose
    image gradient is above the median (drawn with replacement only if there are too few)."""
    gray = cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY)
    grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    valid = view.depth > 0
    if not valid.any():
        raise ValueError("the reference view sees no surface")
    textured = valid & (grad >= np.median(grad[valid]))
    ys, xs = np.nonzero(textured if textured.sum() >= 16 else valid)
    pick = rng.choice(len(ys), num, replace=len(ys) < num)
    ys, xs = ys[pick], xs[pick]
    z = view.depth[ys, xs]
    return lift(view.K, np.stack([xs, ys], 1), z)


class SyntheticPairs(_WorldDataset):
    """Two-view pairs (the sample dict of `datamodules.sampling`): a reference view at a
    random path position and a query near it under a random condition, kept when their overlap is
    in (min_overlap, max_overlap] (up to ``max_tries`` draws; the last one is kept when none
    qualifies, with its true overlap in the sample). Points are lifted from the reference depth
    at textured pixels (all observed)."""

    def __init__(
        self,
        config: WorldConfig,
        length: int,
        split: str = "train",
        seed: int = 0,
        max_num_points3D: int = 256,
        min_overlap: float = 0.3,
        max_overlap: float = 1.0,
        init_pose: tuple[float, float] | None = (0.75, 1.0),
        max_tries: int = 8,
    ):
        super().__init__(config, length, split, seed)
        if max_tries < 1:
            raise ValueError(f"max_tries must be >= 1, got {max_tries}")
        if not 0 <= min_overlap < max_overlap <= 1:
            raise ValueError(
                f"need 0 <= min_overlap < max_overlap <= 1, got {min_overlap}, {max_overlap}"
            )
        self.max_num_points3D, self.init_pose, self.max_tries = (
            max_num_points3D,
            init_pose,
            max_tries,
        )
        self.min_overlap, self.max_overlap = min_overlap, max_overlap

    def __getitem__(self, index: int) -> dict:
        rng, i = self._rng(index)
        kind, scene_seed, scene = self._pick_scene(i, rng)
        for _ in range(self.max_tries):
            T_ref, s, offset = _ref_pose(scene, rng)
            T_q = query_pose(
                scene, s + rng.uniform(-1.5, 1.5), rng, self.config.perturbation, offset
            )
            ref = self._render(scene, T_ref, str(rng.choice(self.config.reference_conditions)), rng)
            query = self._render(scene, T_q, str(rng.choice(self.config.conditions)), rng)
            ratio = overlap(ref, query)
            if self.min_overlap < ratio <= self.max_overlap and (ref.depth > 0).mean() > 0.2:
                break
        points = textured_points(ref, self.max_num_points3D, rng)
        q_from_ref_gt = query.cam_from_world @ np.linalg.inv(ref.cam_from_world)
        return pair_sample(
            self._view(query),
            self._view(ref),
            points,
            np.ones(len(points), bool),
            initial_pose(q_from_ref_gt, self.init_pose, rng),
            ratio,
            f"{kind}-{scene_seed}",
            (2 * i, 2 * i + 1),
        )


class SyntheticTuples(_WorldDataset):
    """Retrieval tuples ``{"images": (2 + num_negatives, 3, H, W), "place": (2 + num_negatives,)}``:
    a query (random condition), a positive (day view of the same place: same scene, within 1.5 m
    along the path, same heading; redrawn up to 8 times until it overlaps the query by more than
    ``min_positive_overlap``, else the last draw) and negatives of the same scene type elsewhere:
    another scene of that type, or the same scene at least ``min_negative_distance`` m (at most
    30 % of the path) away along the path and overlapping the query by at most
    ``max_negative_overlap`` (both ways). Place ids encode (scene seed, heading, path segment of
    <= 5 m); `views` gives the poses of a tuple without rendering it."""

    def __init__(
        self,
        config: WorldConfig,
        length: int,
        split: str = "train",
        seed: int = 0,
        num_negatives: int = 3,
        min_negative_distance: float = 12.0,
        min_positive_overlap: float = 0.3,
        max_negative_overlap: float = 0.05,
    ):
        super().__init__(config, length, split, seed)
        if num_negatives < 0:
            raise ValueError(f"num_negatives must be >= 0, got {num_negatives}")
        self.num_negatives, self.min_negative_distance = num_negatives, min_negative_distance
        self.min_positive_overlap, self.max_negative_overlap = (
            min_positive_overlap,
            max_negative_overlap,
        )

    def _geometry(self, scene: Scene, T: np.ndarray) -> ViewGeometry:
        return ViewGeometry(raycast(scene, T, self.K, self.config.image_size).depth, self.K, T)

    @staticmethod
    def _place(scene: Scene, scene_seed: int, s: float, offset: float) -> int:
        heading = scene.yaw_offsets_deg.index(offset)
        segment = min(5.0, path_length(scene) / 8)
        return (scene_seed * 16 + heading) * 1000 + int(s // segment)

    def views(self, index: int) -> tuple[list[tuple[Scene, np.ndarray, str]], list[int], int]:
        """The (scene, cam_from_world, condition) of every image of tuple ``index``, their place
        ids, and the seed of the rendering noise."""
        rng, i = self._rng(index)
        kind, scene_seed, scene = self._pick_scene(i, rng)
        length = path_length(scene)
        s = rng.uniform(0.0, length)
        offset = float(rng.choice(scene.yaw_offsets_deg))
        place = self._place(scene, scene_seed, s, offset)
        T_q = query_pose(scene, s, rng, self.config.perturbation, offset)
        query = self._geometry(scene, T_q)
        for _ in range(8):
            point, heading = path_frame(scene, s + rng.uniform(-1.5, 1.5))
            T_pos = camera_pose(point, heading + offset + rng.uniform(-5, 5))
            if overlap(query, self._geometry(scene, T_pos)) > self.min_positive_overlap:
                break
        views = [(scene, T_q, str(rng.choice(self.config.conditions))), (scene, T_pos, "day")]
        places = [place, place]
        while len(views) < 2 + self.num_negatives:
            if rng.random() < 0.5:  # same scene, elsewhere
                s_neg = rng.uniform(0.0, length)
                offset_neg = float(rng.choice(scene.yaw_offsets_deg))
                gap = abs(s_neg - s)
                if np.allclose(scene.path[0], scene.path[-1]):  # closed loop
                    gap = min(gap, length - gap)
                if gap < min(self.min_negative_distance, 0.3 * length):
                    continue
                point, heading = path_frame(scene, s_neg)
                T_neg = camera_pose(point, heading + offset_neg)
                negative = self._geometry(scene, T_neg)
                if (
                    max(overlap(query, negative), overlap(negative, query))
                    > self.max_negative_overlap
                ):
                    continue
                scene_neg, seed_neg = scene, scene_seed
            else:  # another place of the same type
                seed_neg = _SPLIT_SEEDS[self.split] + int(rng.integers(self.config.num_scenes))
                if seed_neg == scene_seed:
                    continue
                scene_neg = self.scene(kind, seed_neg)
                s_neg = rng.uniform(0.0, path_length(scene_neg))
                offset_neg = float(rng.choice(scene_neg.yaw_offsets_deg))
                point, heading = path_frame(scene_neg, s_neg)
                T_neg = camera_pose(point, heading + offset_neg)
            views.append((scene_neg, T_neg, "day"))
            places.append(self._place(scene_neg, seed_neg, s_neg, offset_neg))
        return views, places, int(rng.integers(2**31))

    def __getitem__(self, index: int) -> dict:
        views, places, noise_seed = self.views(index)
        rng = np.random.default_rng(noise_seed)
        images = [self._render(sc, T, condition, rng).image for sc, T, condition in views]
        return {
            "images": torch.from_numpy(np.stack(images).transpose(0, 3, 1, 2).copy()),
            "place": torch.tensor(places, dtype=torch.int64),
        }
