"""The checks a refined pose must pass to be called refined (``localization.checks``)."""

import math

import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.localization.checks import (
    count_agreeing,
    map_extent,
    pose_shift,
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
    counts = count_agreeing(CAMERA, pose, [(half, p3d), (shifted, p3d)], max_error=4.0)
    assert counts == [(20, 50), (0, 50)]
    assert count_agreeing(CAMERA, pose, [(p2d[:0], p3d[:0])], max_error=4.0) == []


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
    turn = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))  # 180 deg about y
    backwards = Pose(turn @ pose.R, turn @ pose.t)  # the scene behind the camera
    assert f"{len(p2d)} of the {len(p2d)} PnP inliers fall behind" in refinement_problem(
        backwards, inliers=(p2d, p3d), **common
    )
    assert "agree with the refined" in refinement_problem(drifted, support=[(p2d, p3d)], **common)
    turned = moved(pose, angle=3.0)
    assert "agree with the refined" in refinement_problem(turned, support=[(p2d, p3d)], **common)
    few = [(p2d[:11], p3d[:11])]
    assert "only 11 of 11 matches" in refinement_problem(small, support=few, **common)


def test_pose_shift_is_the_centre_distance_and_the_angle():
    pose = Pose.identity(dtype=torch.float64)
    position, rotation = pose_shift(moved(pose, dx=0.3, angle=7.0), pose)
    assert math.isclose(rotation, 7.0, rel_tol=1e-9)
    # the camera centre of R(x - c) is c: a left translation dx moves it by |dx| after R^T
    assert math.isclose(position, 0.3, rel_tol=1e-9)
    assert pose_shift(pose, pose) == (0.0, 0.0)


def test_a_refinement_from_pnp_may_not_move_beyond_the_shift_bounds():
    """Inliers that agree with a pose far from their PnP pose (a junk image's few clustered
    matches) do not make that pose refined: the move is bounded by a share of their depth."""
    pose, _, p3d = scene()
    common = {"camera": CAMERA, "keyframe_centres": CENTRES, "extent": 40.0, "max_error": 3.0,
              "min_support": 12, "start": pose, "max_shift": (0.1, 5.0)}  # fmt: skip
    depth = float(p3d[:, 2].median())
    for far, within in ((moved(pose, dx=1.2 * depth / 10), moved(pose, dx=0.8 * depth / 10)),
                        (moved(pose, angle=6.0), moved(pose, angle=4.0))):  # fmt: skip
        for refined, ok in ((far, False), (within, True)):
            inliers = (CAMERA.project(refined.transform(p3d))[0], p3d)  # agree with ``refined``
            problem = refinement_problem(refined, inliers=inliers, **common)
            assert (problem == "") == ok, problem
            if not ok:
                assert "moved the PnP pose" in problem and f"depth {depth:.3g}" in problem
            unbounded = {**common, "max_shift": None}
            assert refinement_problem(refined, inliers=inliers, **unbounded) == ""


def test_support_needs_a_share_of_one_candidates_matches():
    """A wrong pose agrees with a few matches among many: the support must be a share of the
    matches of one candidate, as PnP's inlier ratio is."""
    pose, p2d, p3d = scene(n=200)
    wrong = p2d + 40.0  # matches that no pose near ``pose`` explains
    common = {"camera": CAMERA, "keyframe_centres": CENTRES, "extent": 4.0, "max_error": 3.0,
              "min_support": 12, "min_share": 0.1}  # fmt: skip
    mostly_wrong = (torch.cat([p2d[:15], wrong[15:]]), p3d)  # 15 of 200 agree: 7.5 %
    problem = refinement_problem(pose, support=[mostly_wrong], **common)
    assert "only 15 of 200 matches" in problem and "10%" in problem
    enough = (torch.cat([p2d[:25], wrong[25:]]), p3d)  # 25 of 200: 12.5 %
    assert refinement_problem(pose, support=[mostly_wrong, enough], **common) == ""
    # the share and the count hold within one candidate: 15 of 190 (7.9 %) and 10 of 10 (below
    # 12) are 25 of 200 (12.5 %) together, and neither candidate supports the pose
    split = [(torch.cat([p2d[:15], wrong[15:190]]), p3d[:190]), (p2d[190:], p3d[190:])]
    assert "only 10 of 10 matches" in refinement_problem(pose, support=split, **common)
