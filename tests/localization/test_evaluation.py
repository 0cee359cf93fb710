import logging

import numpy as np
import pytest

from dran_lightning.localization import evaluate_poses

IDENTITY = (np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_errors_and_recall():
    gt = {"q/day/a.png": IDENTITY, "q/night/b.png": IDENTITY}
    shifted = (np.array([1.0, 0, 0, 0]), np.array([0.3, 0, 0]))  # centre 0.3 m away
    ev = evaluate_poses(gt, {"q/day/a.png": IDENTITY, "q/night/b.png": shifted})
    assert ev.errors["q/night/b.png"] == pytest.approx((0.3, 0.0))
    assert ev.stats["all"].recall == (0.5, 1.0, 1.0)
    assert ev.stats["q/night"].recall == (0.0, 1.0, 1.0)


@pytest.mark.parametrize("bad", [(float("nan"), 5.0), (0.25, float("inf")), (0.0, 2.0)])
def test_thresholds_must_be_finite_and_positive(bad):
    with pytest.raises(ValueError, match="finite positive"):
        evaluate_poses({"a": IDENTITY}, {"a": IDENTITY}, [bad])


def test_no_name_in_common_is_an_error_and_partial_ones_warn(caplog):
    gt = {"query/a.png": IDENTITY, "query/b.png": IDENTITY}
    # the issue: poses written without the "query/" prefix evaluated to 0 % without a word
    with pytest.raises(ValueError, match=r"none of the 2 .*'a.png'.*'query/a.png'"):
        evaluate_poses(gt, {"a.png": IDENTITY, "b.png": IDENTITY})
    with caplog.at_level(logging.WARNING):
        ev = evaluate_poses(gt, {"query/a.png": IDENTITY, "c.png": IDENTITY})
    assert "1 estimated poses have no ground truth" in caplog.text
    assert ev.stats["all"].num_missing == 1
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert evaluate_poses(gt, {}).stats["all"].recall == (0.0, 0.0, 0.0)
    assert "no estimated pose" in caplog.text
