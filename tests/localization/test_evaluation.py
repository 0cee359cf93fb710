import logging
import math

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


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of one unit quaternion (w, x, y, z), written out."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def test_the_vectorised_evaluation_equals_a_per_query_computation():
    rng = np.random.default_rng(4)
    n, thresholds = 600, [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0), (0.05, 0.5)]
    names = [f"{('q/day', 'q/night', 'q/day/phone', '')[i % 4]}/{i}.png".lstrip("/")
             for i in range(n)]  # fmt: skip
    gt, estimates = {}, {}
    for i, name in enumerate(names):
        q = rng.normal(size=4)
        gt[name] = (q / np.linalg.norm(q) * np.sign(q[0]), rng.uniform(-20, 20, 3))
        if i % 7:  # every 7th query has no estimate
            dq = rng.normal(scale=rng.choice([1e-3, 1e-2, 5e-2]), size=4)
            dc = rng.normal(scale=rng.choice([0.05, 0.3, 2.0]), size=3)
            estimates[name] = (gt[name][0] + dq, gt[name][1] + dc)
    estimates = dict(reversed(estimates.items()))  # the order of the estimates does not matter
    ev = evaluate_poses(gt, estimates, thresholds)

    errors = {}
    for name, (q_gt, t_gt) in gt.items():
        if name not in estimates:
            errors[name] = (np.inf, 180.0)
            continue
        q, t = estimates[name]
        R_gt, R = _rotation(q_gt), _rotation(q)
        centre_error = np.linalg.norm(-R_gt.T @ t_gt + R.T @ t)
        cos = np.clip((np.trace(R_gt.T @ R) - 1) / 2, -1, 1)
        errors[name] = (centre_error, np.degrees(np.arccos(cos)))
    assert list(ev.errors) == names
    for name in names:
        assert ev.errors[name] == pytest.approx(errors[name], rel=1e-9, abs=1e-9)
    groups = {"all": names}
    for name in names:
        groups.setdefault(name.rpartition("/")[0], []).append(name)
    assert list(ev.stats) == ["all", *sorted(g for g in groups if g != "all")]
    for cond, members in groups.items():
        s = ev.stats[cond]
        assert s.num_queries == len(members)
        assert s.num_missing == sum(m not in estimates for m in members)
        for (t_max, r_max), recall in zip(thresholds, s.recall):
            within = [errors[m][0] <= t_max and errors[m][1] <= r_max for m in members]
            assert recall == sum(within) / len(members)
        assert s.median_t == pytest.approx(float(np.median([errors[m][0] for m in members])))
        assert s.median_R == pytest.approx(float(np.median([errors[m][1] for m in members])))
    assert 0 < ev.stats["all"].recall[0] < ev.stats["all"].recall[2] < 1  # the thresholds bite


def test_subset_recall_kept_share_and_share_of_the_correct_kept():
    from dran_lightning.localization.evaluation import evaluate_subset, format_subset

    far = (np.array([1.0, 0, 0, 0]), np.array([3.0, 0, 0]))
    gt = {f"q/{c}/{i}.png": IDENTITY for c in ("day", "night") for i in range(4)}
    estimates = {**gt, "q/day/3.png": far, "q/night/2.png": far, "q/night/3.png": far}
    kept = {"q/day/0.png", "q/day/1.png", "q/day/3.png", "q/night/0.png", "unknown.png"}
    ev = evaluate_poses(gt, estimates)
    stats = evaluate_subset(ev, kept)
    assert list(stats) == ["all", "q/day", "q/night"]
    day, night, every = stats["q/day"], stats["q/night"], stats["all"]
    assert (day.num_queries, day.num_kept, day.kept) == (4, 3, 0.75)
    assert day.recall[0] == pytest.approx(2 / 3) and day.kept_correct[0] == pytest.approx(2 / 3)
    assert (night.num_kept, night.recall[0], night.kept_correct[0]) == (1, 1.0, 0.5)
    assert (every.num_kept, every.recall[0]) == (4, 0.75)
    assert every.kept_correct[0] == pytest.approx(3 / 5)
    assert math.isnan(evaluate_subset(ev, set())["all"].recall[0])
    table = format_subset(stats, ev.thresholds, "reliable")
    assert table.splitlines()[0] == "reliable"
    assert "3/4  75%" in table and "66.7% /  66.7% kept" in table
