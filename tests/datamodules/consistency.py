"""Geometry checks shared by the datamodule tests: the reference points of a pair land on the
same content in both views."""

from __future__ import annotations

import numpy as np
import torch

from dran_lightning.geometry import Camera, Pose


def _sample(image: torch.Tensor, p2d: torch.Tensor) -> torch.Tensor:
    """Bilinear colours (N, 3) of a (3, H, W) image at pixels (N, 2) (pixel-centre convention)."""
    h, w = image.shape[-2:]
    grid = p2d / torch.tensor([w - 1, h - 1], dtype=p2d.dtype) * 2 - 1
    out = torch.nn.functional.grid_sample(
        image[None].double(), grid[None, None], align_corners=True
    )
    return out[0, :, 0].T


def photometric_errors(batch: dict, b: int = 0) -> tuple[float, float, int]:
    """Median absolute colour difference between the projections of element ``b``'s reference
    points into the reference and the query (observed points valid in both; the median ignores
    the few occluded in the query), the same with the query colours shuffled, and the number of
    points compared."""
    ref, query = batch["ref"], batch["query"]
    p3d = ref["points3D"][b].double()
    p_ref, valid_ref = Camera(ref["camera"][b].double()).project(p3d)
    q_from_ref = Pose.from_matrix(batch["T_r2q_gt"][b].double())
    p_q, valid_q = Camera(query["camera"][b].double()).project(q_from_ref.transform(p3d))
    valid = valid_ref & valid_q & ref["points3D_observed"][b]
    c_ref = _sample(ref["image"][b], p_ref[valid])
    c_q = _sample(query["image"][b], p_q[valid])
    shuffled = c_q[torch.from_numpy(np.random.default_rng(0).permutation(len(c_q)))]
    err = (c_ref - c_q).abs().mean(1).median().item()
    return err, (c_ref - shuffled).abs().mean(1).median().item(), int(valid.sum())
