"""Under the reference preset, the matches reach PnP as the reference's do (docs/reference.md §4.1,
4.2 steps 7-8) and OpenCV keeps the reference's inliers."""

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dran_lightning.geometry import Camera, Pose
from dran_lightning.localization.database import Keyframe
from dran_lightning.localization.options import LocalizerOptions, preset_options
from dran_lightning.localization.rerank import candidate_matches, reference_order, rerank
from tests.localization.test_reference_steps import reference_loop

H, W = 240, 320
h, w = H // 4, W // 4


class StandInDatabase:
    """The keyframes of a map database as :func:`candidate_matches` reads them, and the points
    each keyframe observes in its 2D-point order."""

    basis = None

    def __init__(self, keyframes: list[Keyframe], observed: list[torch.Tensor]):
        self.keyframes, self.observed = keyframes, observed

    def keyframe(self, index: int) -> Keyframe:
        return self.keyframes[index]

    def observed_in_keypoint_order(self, index: int) -> torch.Tensor:
        return self.observed[index]


def reference_lists(keypoint_orders: list[list[int]]) -> dict[int, list[int]]:
    """The reference's points per candidate (docs/reference.md §4.1): a dictionary of the points
    filled candidate after candidate, each point mapped to the set of candidates observing it,
    then inverted in the dictionary's order."""
    observers: dict[int, set[int]] = {}
    for candidate, points in enumerate(keypoint_orders):
        for point in points:
            observers.setdefault(point, set()).add(candidate)
    lists: dict[int, list[int]] = {}
    for point, candidates in observers.items():
        for candidate in candidates:
            lists.setdefault(candidate, []).append(point)
    return lists


@pytest.fixture(scope="module")
def scene():
    """A query hypercolumn and two keyframes sharing points: the points' hypercolumns are noisy
    copies of the query's cells at their projection (inliers, a few pixels off) or at a random cell
    (30 % outliers)."""
    g = torch.Generator().manual_seed(7)
    colmap = Camera.from_model(
        "OPENCV", 640, 480, [500.0, 505.0, 322.0, 238.0, -0.08, 0.02, 1e-3, -2e-3]
    )
    camera = colmap.scale(0.5)  # the network resolution: K in the -0.5 convention, scaled
    q_from_world = Pose.from_aa(
        torch.tensor([0.04, -0.1, 0.02], dtype=torch.float64),
        torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64),
    )
    num = 400
    cells = torch.randperm(h * w, generator=g)[:num]
    pixels = torch.stack([cells % w, cells // w], -1).double() * 4 + 2
    depth = 4 + 6 * torch.rand(num, generator=g, dtype=torch.float64)
    p3d = q_from_world.inv().transform(camera.unproject(pixels, depth))
    # errors of several pixels: some matches lie near the 12 px threshold
    p3d = p3d + 0.15 * torch.randn(num, 3, generator=g, dtype=torch.float64)
    outlier = torch.rand(num, generator=g) < 0.3
    cells[outlier] = torch.randint(0, h * w, (int(outlier.sum()),), generator=g)
    query = F.normalize(torch.randn(64, h, w, generator=g, dtype=torch.float64), dim=0).float()
    hypercolumns = query.reshape(64, -1)[:, cells].T + 0.05 * torch.randn(num, 64, generator=g)
    # keyframe 0 observes points 0-279, keyframe 1 points 120-399, each in its own 2D-point
    # order; keyframe 0 keeps 3 in 4 of them (the others invalid in its maps), keyframe 1 all
    observed = [torch.randperm(280, generator=g), 120 + torch.randperm(280, generator=g)]
    kept = [observed[0][torch.rand(280, generator=g) < 0.75], observed[1]]
    keyframes = [Keyframe(p3d[k], hypercolumns[k], (), (), point_index=k) for k in kept]
    return StandInDatabase(keyframes, observed), query, camera, [o.tolist() for o in observed]


def reference_pnp(p2d: np.ndarray, p3d: np.ndarray, camera: Camera):
    """OpenCV called argument by argument as docs/reference.md §4.2 step 8 describes it."""
    points_2D = np.asarray(p2d, dtype=np.float32).reshape(-1, 1, 2)
    points_3D = np.asarray(p3d, dtype=np.float64).reshape(-1, 1, 3)
    fx, fy, cx, cy = camera.f.tolist() + camera.c.tolist()  # PixLoc convention
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    dist = np.array([*camera.dist[:2].tolist(), 0.0, 0.0])
    assert len(points_2D) > 12
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        points_3D, points_2D, K, dist, iterationsCount=5000, reprojectionError=12.0,
        flags=cv2.SOLVEPNP_P3P,
    )  # fmt: skip
    assert found and len(inliers) >= 5
    index = inliers[:, 0]
    ok, rvec, tvec = cv2.solvePnP(
        points_3D[index], points_2D[index], K, dist, rvec, tvec, useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )  # fmt: skip
    assert ok
    return index, cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def test_reference_order_is_first_appearance_over_the_candidates():
    observed = [torch.tensor([5, 3, 9]), torch.tensor([7, 9, 2, 3]), torch.tensor([2, 8, 7])]
    kept = [torch.tensor([9, 5]), torch.tensor([7, 2, 3]), torch.tensor([8, 7, 2])]
    lists = reference_lists([i.tolist() for i in observed])
    assert [lists[0], lists[1], lists[2]] == [[5, 3, 9], [3, 9, 7, 2], [7, 2, 8]]
    orders = reference_order(observed, kept)
    # 3 comes first in candidate 1, though candidate 0 does not keep it
    assert [k[o].tolist() for k, o in zip(kept, orders)] == [[5, 9], [3, 7, 2], [7, 2, 8]]
    empty = torch.tensor([], dtype=torch.int64)
    assert [o.tolist() for o in reference_order([empty], [empty])] == [[]]
    with pytest.raises(ValueError, match="does not observe"):
        reference_order(observed, [torch.tensor([5]), torch.tensor([8]), empty])


def test_preset_matches_arrive_in_the_reference_order_and_pixels(scene):
    database, query, camera, orders = scene
    options = preset_options("reference")
    ours = candidate_matches(database, [0, 1], query, camera, options)
    lists = reference_lists(orders)
    for k, (p2d, p3d) in enumerate(ours):
        kf = database.keyframes[k]
        rows = {int(i): r for r, i in enumerate(kf.point_index)}
        listed = [rows[i] for i in lists[k] if i in rows]  # its valid points, in its order
        accepted, pixels = reference_loop(kf.hypercolumn[listed], query, (H, W), factor=0.12)
        assert accepted.mean() > 0.9  # 0.12 h w accepts nearly every point (§10.3)
        np.testing.assert_array_equal(p2d.numpy(), pixels[accepted].astype(np.float32))
        np.testing.assert_array_equal(p3d.numpy(), kf.p3d[listed].numpy()[accepted])
    # the second keyframe's stored order is not the reference's: the option changes it
    kept = candidate_matches(
        database, [0, 1], query, camera, replace(options, match_order="keyframe")
    )
    assert torch.equal(kept[0][1], ours[0][1]) and not torch.equal(kept[1][1], ours[1][1])
    # nor is the first appearance among the kept points alone
    alone = StandInDatabase(database.keyframes, [kf.point_index for kf in database.keyframes])
    kept = candidate_matches(alone, [0, 1], query, camera, options)
    assert not torch.equal(kept[1][1], ours[1][1])


def test_preset_pnp_keeps_the_reference_inliers(scene):
    database, query, camera, _ = scene
    options = preset_options("reference")
    matches = candidate_matches(database, [0, 1], query, camera, options)
    candidate = rerank([0, 1], matches, camera, options).candidates[1]
    index, R, t = reference_pnp(candidate.p2d.numpy(), candidate.p3d.numpy(), camera)
    assert candidate.pnp.success and candidate.pnp.num_inliers == len(index)
    assert np.flatnonzero(candidate.pnp.inlier_mask).tolist() == sorted(index.tolist())
    np.testing.assert_array_equal(candidate.pnp.q_from_world.R.numpy(), R)
    np.testing.assert_array_equal(candidate.pnp.q_from_world.t.numpy(), t)
    # in the keyframe's stored order, RANSAC draws other samples and keeps other inliers
    stored_order = replace(options, match_order="keyframe")
    matches = candidate_matches(database, [0, 1], query, camera, stored_order)
    stored = rerank([0, 1], matches, camera, stored_order)
    inliers = {tuple(p) for p in candidate.p3d[candidate.pnp.inlier_mask].tolist()}
    other = stored.candidates[1]
    assert inliers != {tuple(p) for p in other.p3d[other.pnp.inlier_mask].tolist()}


def test_reference_order_needs_the_point_ids(scene):
    database, query, camera, _ = scene
    kf = database.keyframes[0]
    bare = StandInDatabase([Keyframe(kf.p3d, kf.hypercolumn, (), ())], database.observed)
    with pytest.raises(ValueError, match="needs the point ids"):
        candidate_matches(bare, [0], query, camera, preset_options("reference"))
    assert len(candidate_matches(bare, [0], query, camera, LocalizerOptions())[0][0]) > 0
