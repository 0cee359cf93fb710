"""benchmarks/bench_suite.py: its metrics on hand-made errors, the focal lengths of its streets,
and ``--quick`` end to end with the fields of its JSON report."""

from __future__ import annotations

import json
import math

import pytest

from .benchmark_scripts import load_benchmark


def _script():
    return load_benchmark("bench_suite")


def test_metrics_of_hand_made_errors():
    bench = _script()
    errors = [(0.1, 1.0), (0.4, 4.0), (3.0, 9.0), (10.0, 1.0), (math.inf, 180.0)]
    statuses = ["refined", "refined", "pnp_only", "refined", "failed"]
    reliable = [True, False, False, True, False]
    m = bench.metrics(errors, statuses, reliable)
    assert m["queries"] == 5
    assert m["recall"] == pytest.approx([20.0, 40.0, 60.0])
    assert (m["median_t"], m["median_R"]) == (3.0, 4.0)
    # refined: queries 0, 1 and 3, of which 3 (10 m off) is wrong at (5 m, 10 deg)
    assert m["refined"] == 3 and m["refined_precision"] == pytest.approx(200 / 3)
    # reliable: queries 0 and 3
    assert m["reliable"] == 2 and m["reliable_precision"] == 50.0
    assert m["wrong_reliable"] == 1


def test_metrics_without_refined_or_reliable_poses():
    bench = _script()
    errors = [(math.inf, 180.0), (math.inf, 180.0), (0.1, 0.5)]
    m = bench.metrics(errors, ["failed", "failed", "pnp_only"], [False] * 3)
    assert m["recall"] == pytest.approx([100 / 3] * 3)
    assert m["median_t"] is None and m["median_R"] == 180.0
    assert (m["refined"], m["refined_precision"]) == (0, None)
    assert (m["reliable"], m["reliable_precision"], m["wrong_reliable"]) == (0, None, 0)
    with pytest.raises(ValueError, match="2 statuses"):
        bench.metrics(errors, ["failed", "failed"], [False] * 3)


def test_the_hard_focal_lengths_are_fractions_of_the_width():
    from dran_lightning.world import pinhole_K

    bench = _script()
    street = bench.SUITES["hard"][0]
    for focal in (street.focal, street.query_focal):
        K = pinhole_K(320, 240, bench.fov_of_focal(focal))
        assert K[0, 0] == pytest.approx(focal * 320)
    assert (street.focal, street.query_focal) == (0.9, 0.7)


def test_quick_writes_every_field_in_range(tmp_path):
    """One tiny street (8 keyframes, 2 day + 2 night queries) with the embedded model."""
    bench = _script()
    out = tmp_path / "suite.json"
    assert bench.main(["--quick", "--cache", str(tmp_path / "cache"), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = report["rows"]
    assert [(r["suite"], r["condition"]) for r in rows] == [
        ("quick", "day"), ("quick", "night"), ("quick", "all")
    ]  # fmt: skip
    assert [r["queries"] for r in rows] == [2, 2, 4] and len(report["queries"]) == 4
    for r in rows:
        assert r["checkpoint"] == "embedded"
        assert len(r["recall"]) == 3 and all(0.0 <= x <= 100.0 for x in r["recall"])
        assert r["recall"] == sorted(r["recall"])  # looser thresholds recall at least as much
        for median in (r["median_t"], r["median_R"]):
            assert median is None or median >= 0.0
        for kind in ("refined", "reliable"):
            assert 0 <= r[kind] <= r["queries"]
            precision = r[f"{kind}_precision"]
            assert (precision is None) == (r[kind] == 0)
            assert precision is None or 0.0 <= precision <= 100.0
        assert 0 <= r["wrong_reliable"] <= r["reliable"]
    # the street and its map database stay cached for the next run
    (street,) = (tmp_path / "cache").iterdir()
    assert (street / "done").is_file() and (street / "db-embedded.h5").is_file()
