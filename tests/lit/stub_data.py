"""Tiny stand-in datamodules and a quiet Trainer for the Lightning tests.

The data are textured planes rendered in torch.

Pairs follow the batch layout of docs/architecture.md; retrieval tuples are views of textured
planes, one texture per place.
"""

from __future__ import annotations

import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from dran_lightning.geometry import Pose

DEPTH = 4.0
EXTENT = 3.0  # the texture covers [-EXTENT, EXTENT]^2 on the plane z = DEPTH (reference frame)


def texture(generator: torch.Generator) -> torch.Tensor:
    """A smooth random colour texture, (1, 3, 64, 64) in [0, 1]."""
    coarse = torch.rand(1, 3, 8, 8, generator=generator)
    fine = torch.rand(1, 3, 32, 32, generator=generator)
    up = F.interpolate(coarse, size=64, mode="bicubic", align_corners=False)
    return (0.6 * up + 0.4 * F.interpolate(fine, size=64, mode="bilinear")).clamp(0, 1)


def intrinsics(size: int) -> torch.Tensor:
    f = 0.9 * size
    c = (size - 1) / 2
    return torch.tensor([size, size, f, f, c, c, 0.0, 0.0, 0.0, 0.0])


def render(tex: torch.Tensor, camera: torch.Tensor, cam_from_ref: Pose) -> torch.Tensor:
    """Render the plane z = DEPTH (reference frame) seen by a camera, (3, H, W)."""
    w, h = int(camera[0]), int(camera[1])
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    rays = torch.stack(
        [(u - camera[4]) / camera[2], (v - camera[5]) / camera[3], torch.ones_like(u)], -1
    )
    ref_from_cam = cam_from_ref.inv()
    origin = ref_from_cam.t
    direction = rays @ ref_from_cam.R.T
    lam = (DEPTH - origin[2]) / direction[..., 2]
    xy = origin[:2] + lam[..., None] * direction[..., :2]
    return F.grid_sample(tex, (xy / EXTENT)[None], align_corners=True, padding_mode="reflection")[0]


def random_pose(generator: torch.Generator, rot_deg: float, trans: float) -> Pose:
    aa = (torch.rand(3, generator=generator) * 2 - 1) * torch.deg2rad(torch.tensor(rot_deg))
    t = (torch.rand(3, generator=generator) * 2 - 1) * trans
    return Pose.from_aa(aa, t)


class PairsDataset(Dataset):
    def __init__(self, length: int, size: int, num_points: int, seed: int):
        self.length, self.size, self.num_points, self.seed = length, size, num_points, seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        g = torch.Generator().manual_seed(self.seed * 1000 + index)
        tex = texture(g)
        camera = intrinsics(self.size)
        q_from_ref = random_pose(g, 3.0, 0.15)
        uv = torch.rand(self.num_points, 2, generator=g) * (self.size - 1)
        xy = (uv - camera[4:6]) / camera[2:4] * DEPTH
        points = torch.cat([xy, torch.full((self.num_points, 1), DEPTH)], -1)
        a = torch.empty(1).uniform_(0.75, 1.0, generator=g)
        init = Pose.from_aa(a * _log_rotation(q_from_ref.R), a * q_from_ref.t)
        identity = torch.eye(4)
        return {
            "ref": {
                "image": render(tex, camera, Pose.identity()),
                "camera": camera,
                "T_w2cam": identity,
                "points3D": points,
                "points3D_observed": torch.ones(self.num_points, dtype=torch.bool),
            },
            "query": {
                "image": render(tex, camera, q_from_ref),
                "camera": camera,
                "T_w2cam": q_from_ref.matrix(),
            },
            "T_r2q_gt": q_from_ref.matrix(),
            "T_r2q_init": init.matrix(),
            "overlap": torch.tensor(1.0),
            "scene": "plane",
        }


def _log_rotation(R: torch.Tensor) -> torch.Tensor:
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    return rotation_matrix_to_axis_angle(R[None])[0]


class TuplesDataset(Dataset):
    """(query, positive, negatives) views; place p has texture seed p."""

    def __init__(self, length: int, size: int, num_places: int, num_neg: int, seed: int):
        self.length, self.size, self.num_places, self.num_neg = length, size, num_places, num_neg
        self.seed = seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        g = torch.Generator().manual_seed(self.seed * 1000 + index)
        order = torch.randperm(self.num_places, generator=g)
        places = [int(order[0])] * 2 + [int(p) for p in order[1 : 1 + self.num_neg]]
        camera = intrinsics(self.size)
        images = [
            render(texture(torch.Generator().manual_seed(p)), camera, random_pose(g, 5.0, 0.3))
            for p in places
        ]
        return {"images": torch.stack(images), "place": torch.tensor(places)}


class StubPairsDataModule(pl.LightningDataModule):
    def __init__(
        self,
        size: int = 64,
        num_points: int = 64,
        train_length: int = 4,
        val_length: int = 2,
        batch_size: int = 2,
    ):
        super().__init__()
        self.size, self.num_points, self.batch_size = size, num_points, batch_size
        self.train_length, self.val_length = train_length, val_length

    def train_dataloader(self) -> DataLoader:
        data = PairsDataset(self.train_length, self.size, self.num_points, seed=0)
        return DataLoader(data, batch_size=self.batch_size)

    def val_dataloader(self) -> DataLoader:
        data = PairsDataset(self.val_length, self.size, self.num_points, seed=1)
        return DataLoader(data, batch_size=self.batch_size)


class StubRetrievalDataModule(pl.LightningDataModule):
    def __init__(
        self,
        size: int = 64,
        num_places: int = 8,
        num_neg: int = 3,
        train_length: int = 4,
        val_length: int = 4,
        batch_size: int = 2,
    ):
        super().__init__()
        self.size, self.num_places, self.num_neg, self.batch_size = (
            size,
            num_places,
            num_neg,
            batch_size,
        )
        self.train_length, self.val_length = train_length, val_length

    def train_dataloader(self) -> DataLoader:
        data = TuplesDataset(self.train_length, self.size, self.num_places, self.num_neg, seed=0)
        return DataLoader(data, batch_size=self.batch_size)

    def val_dataloader(self) -> DataLoader:
        data = TuplesDataset(self.val_length, self.size, self.num_places, self.num_neg, seed=1)
        return DataLoader(data, batch_size=self.batch_size)


def quiet_trainer(root, **kwargs) -> pl.Trainer:
    """A CPU Trainer without logger, checkpoints, progress bar or sanity check (overridable)."""
    defaults = {
        "accelerator": "cpu",
        "logger": False,
        "enable_checkpointing": False,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "num_sanity_val_steps": 0,
        "default_root_dir": root,
    }
    return pl.Trainer(**{**defaults, **kwargs})
