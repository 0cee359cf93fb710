"""The confidence measures of a pose and the ``reliable`` rule on constructed cases."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.localization.confidence import (
    DEFAULT_RULE,
    Confidence,
    covariance_sizes,
    measure,
)

GOOD = Confidence(
    num_inliers=200, num_matches=600, inlier_ratio=1 / 3, reprojection=3.0, sigma_position=0.002,
    sigma_rotation=0.01, pnp_sigma_position=0.02, pnp_sigma_rotation=0.1, shift_position=0.1,
    shift_rotation=0.5, depth=10.0, cost=0.01,
)  # fmt: skip


def test_covariance_sizes_are_the_largest_one_sigma_of_each_block():
    covariance = np.diag([0.01, 0.04, 0.09, 1e-6, 4e-6, math.radians(0.5) ** 2])
    position, rotation = covariance_sizes(covariance)
    assert position == pytest.approx(0.3) and rotation == pytest.approx(0.5)
    assert covariance_sizes(None) == (math.inf, math.inf)
    assert covariance_sizes(np.full((6, 6), np.inf)) == (math.inf, math.inf)


def test_measure_reprojection_and_shift_of_a_moved_pose():
    camera = Camera.from_model("PINHOLE", 512, 384, [400.0, 400.0, 256.0, 192.0])
    truth = Pose.identity(dtype=torch.float64)
    rng = np.random.default_rng(0)
    p3d = torch.from_numpy(np.c_[rng.uniform(-2, 2, (50, 2)), np.full(50, 10.0)])
    p2d, _ = camera.project(p3d)
    moved = Pose(torch.eye(3, dtype=torch.float64), torch.tensor([0.05, 0.0, 0.0]).double())
    c = measure(moved, camera, None, depth=10.0, pnp_pose=truth, pnp_covariance=np.eye(6) * 4e-4,
                inliers=(p2d, p3d), num_matches=200, cost=0.5)  # fmt: skip
    # a 0.05 sideways shift at depth 10 moves every point 400 * 0.05 / 10 = 2 px, 4 px at 1024
    assert c.reprojection == pytest.approx(4.0)
    assert c.shift_position == pytest.approx(0.05) and c.shift_rotation == pytest.approx(
        0, abs=1e-6
    )
    assert (c.num_inliers, c.num_matches, c.inlier_ratio) == (50, 200, 0.25)
    assert c.sigma_position == math.inf and c.pnp_sigma_position == pytest.approx(0.02)
    assert c.pnp_sigma_rotation == pytest.approx(math.degrees(0.02)) and c.cost == 0.5
    alone = measure(moved, camera, np.eye(6) * 1e-4, depth=10.0)
    assert alone.num_inliers == 0 and alone.reprojection == math.inf
    assert alone.shift_position == math.inf and alone.sigma_position == pytest.approx(0.01)


def test_rule_keeps_a_supported_pose_and_names_each_failed_bound():
    assert DEFAULT_RULE.problem("refined", GOOD) == ""
    assert DEFAULT_RULE.problem("pnp_only", GOOD) == ""
    for status in ("retrieval_only", "prior_only", "failed"):
        assert "not a pose from the sparse matches" in DEFAULT_RULE.problem(status, GOOD)
    assert DEFAULT_RULE.problem("refined", None)
    r = DEFAULT_RULE
    cases = {
        "PnP inliers": {"num_inliers": r.min_inliers - 1},
        "inlier ratio": {"inlier_ratio": 0.99 * r.min_inlier_ratio},
        "fewer than": {
            "num_inliers": r.few_inliers - 1,
            "inlier_ratio": 0.99 * r.few_inliers_ratio,
        },
        "reproject": {"reprojection": 1.01 * r.max_reprojection},
        "PnP 1-sigma position": {"pnp_sigma_position": 1.01 * r.max_sigma_position * GOOD.depth},
        "PnP 1-sigma rotation": {"pnp_sigma_rotation": 1.01 * r.max_sigma_rotation},
        "moved": {"shift_position": 1.01 * r.max_shift_position * GOOD.depth},
        "turned": {"shift_rotation": 1.01 * r.max_shift_rotation},
    }
    for words, change in cases.items():
        problem = r.problem("refined", replace(GOOD, **change))
        assert words in problem and problem.count(";") == 0, (words, problem)
    # the junk queries' PnP (a few tens of consistent matches among thousands) is never reliable
    junk = replace(GOOD, num_inliers=60, num_matches=1200, inlier_ratio=0.05)
    assert "inlier ratio" in r.problem("refined", junk)
    # a look-alike place's PnP (tens of inliers, under a quarter of its matches) is not
    # reliable; as many inliers with a larger share, or that share with many inliers, are
    look_alike = replace(GOOD, num_inliers=31, num_matches=170, inlier_ratio=31 / 170)
    assert "fewer than 40" in r.problem("refined", look_alike)
    assert r.problem("refined", replace(look_alike, num_matches=100, inlier_ratio=0.31)) == ""
    assert r.problem("pnp_only", replace(GOOD, num_inliers=147, inlier_ratio=0.18)) == ""
    # a PnP pose that its refinement did not confirm needs a quarter of its matches as inliers
    unconfirmed = replace(GOOD, num_inliers=51, num_matches=261, inlier_ratio=51 / 261,
                          unconfirmed=True)  # fmt: skip
    assert "did not confirm" in r.problem("pnp_only", unconfirmed)
    assert r.problem("pnp_only", replace(unconfirmed, unconfirmed=False)) == ""
    assert r.problem("pnp_only", replace(unconfirmed, inlier_ratio=0.27)) == ""
    # the LM's covariance is reported, not judged (see the module docstring)
    assert r.problem("refined", replace(GOOD, sigma_position=1e3, sigma_rotation=90.0)) == ""
    # a singular covariance (inf) and a missing PnP (inf reprojection and shift) fail
    assert "1-sigma" in r.problem("refined", replace(GOOD, pnp_sigma_position=math.inf))
    assert r.problem("refined", replace(GOOD, reprojection=math.inf, shift_position=math.inf))
    # the position bounds are relative to the depth: the same pose in a map 10x larger passes
    large = replace(GOOD, pnp_sigma_position=0.2, shift_position=1.0, depth=100.0)
    assert r.problem("refined", large) == ""


def test_confidence_record_round_trips_through_json():
    c = replace(GOOD, reprojection=math.inf, cost=math.nan)
    back = Confidence.from_record(json.loads(json.dumps(c.to_record())))
    assert back.reprojection == math.inf and math.isnan(back.cost)
    assert replace(back, cost=0.01) == replace(c, cost=0.01)
    older = {k: v for k, v in c.to_record().items() if k != "unconfirmed"}  # an earlier record
    assert Confidence.from_record(older).unconfirmed is False
