"""The checks a refined pose must pass to be called refined (``localization.checks``)."""

import math

import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.localization.checks import (
    count_agreeing,
    map_extent,
    refinement_problem,
    reprojection_errors,
)

CAMERA = Camera.from_model("PINHOLE", 320, 240, [200.0, 200.0, 160.0, 120.0])
CENTRES = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]], dtype=torch.float64)


def scene(seed=0, n=50):
    g = torch.Generator().manual_seed(seed)
    p3d = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 3.0, 4.0])
    p3d += torch.tensor([-2.0, -1.5, 4.0], dtype=torch.float64)
    pose = Pose.identity(dtype=torch.float64)
    p2d, visible = CAMERA.project(pose.transform(p3d))
    assert visible.all()
    return pose, p2d, p3d


def moved(pose, dx=0.0, angle=0.0):
    delta = torch.tensor([dx, 0, 0, 0, math.radians(angle), 0], dtype=torch.float64)
    return pose.retract(delta)


def test_reprojection_errors_and_agreement():
    pose, p2d, p3d = scene()
    assert reprojection_errors(CAMERA, pose, p2d, p3d).abs().max() < 1e-9
    shifted = p2d + torch.tensor([3.0, 4.0], dtype=torch.float64)
    torch.testing.assert_close(
        reprojection_errors(CAMERA, pose, shifted, p3d), torch.full((50,), 5.0, dtype=torch.float64)
    )
    behind = p3d * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    assert torch.isinf(reprojection_errors(CAMERA, pose, p2d, behind)).all()
    half = torch.cat([p2d[:20], shifted[20:]])
    assert count_agreeing(CAMERA, pose, [(half, p3d), (shifted, p3d)], max_error=4.0) == 20
    assert count_agreeing(CAMERA, pose, [], max_error=4.0) == 0


def test_map_extent_is_the_keyframe_diagonal_or_the_scene_depth():
    assert map_extent(CENTRES, scene_depth=1.0) == 4.0
    assert map_extent(CENTRES[:1], scene_depth=6.5) == 6.5


def test_each_check_rejects_what_it_should():
    pose, p2d, p3d = scene()
    common = {"camera": CAMERA, "keyframe_centres": CENTRES, "extent": 4.0, "max_error": 3.0,
              "min_support": 12}  # fmt: skip
    small = moved(pose, dx=0.002)
    assert refinement_problem(small, inliers=(p2d, p3d), **common) == ""
    assert refinement_problem(small, support=[(p2d, p3d)], **common) == ""

    far = Pose(pose.R, torch.tensor([-20.0, 0, 0], dtype=torch.float64))  # camera at x = 20
    assert "from the nearest keyframe" in refinement_problem(far, **common)
    drifted = moved(pose, dx=0.4)
    assert "PnP inliers reproject" in refinement_problem(drifted, inliers=(p2d, p3d), **common)
    assert "matches agree" in refinement_problem(drifted, support=[(p2d, p3d)], **common)
    turned = moved(pose, angle=3.0)
    assert "matches agree" in refinement_problem(turned, support=[(p2d, p3d)], **common)
    few = [(p2d[:11], p3d[:11])]
    assert "only 11 matches agree" in refinement_problem(small, support=few, **common)
