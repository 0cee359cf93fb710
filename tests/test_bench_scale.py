"""benchmarks/bench_scale.py: its city is deterministic, and ``--json`` writes the required keys."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pycolmap

from .benchmark_scripts import load_benchmark


def _script():
    return load_benchmark("bench_scale")


def test_the_city_is_deterministic_and_its_streets_lie_apart(tmp_path):
    bench = _script()
    city = bench.City(image_size=(96, 72), street_keyframes=4, max_corners=300)
    first = [bench.render_street(city, s, tmp_path / "a") for s in range(2)]
    again = bench.render_street(city, 1, tmp_path / "b")
    names = sorted(p.name for p in (tmp_path / "a/images/db/s0001").iterdir())
    assert len(names) == 4
    _, mismatch, errors = filecmp.cmpfiles(
        tmp_path / "a/images/db/s0001", tmp_path / "b/images/db/s0001", names, shallow=False
    )
    assert (mismatch, errors) == ([], [])
    a, b = pycolmap.Reconstruction(str(first[1])), pycolmap.Reconstruction(str(again))
    assert a.num_points3D() == b.num_points3D() > 0
    xyz = lambda rec: np.array([p.xyz for _, p in sorted(rec.points3D.items())])  # noqa: E731
    np.testing.assert_array_equal(xyz(a), xyz(b))
    # the second street is moved by its grid offset: its points lie at least 100 m away
    zero = pycolmap.Reconstruction(str(first[0]))
    assert np.abs(xyz(a)[:, :2].mean(0) - xyz(zero)[:, :2].mean(0)).max() > 100.0


def test_wrong_poses_names_the_trusted_poses_outside_the_loosest_threshold():
    wrong_poses = _script().wrong_poses
    errors = {"a": (0.1, 1.0), "b": (5.5, 3.0), "c": (1.0, 12.0), "d": (9.0, 90.0),
              "e": (5.0, 10.0)}  # fmt: skip
    trusted = {"a": (True, True), "b": (True, True), "c": (True, False), "d": (False, False),
               "e": (True, True)}  # fmt: skip
    assert wrong_poses(errors, trusted) == {"wrong_refined": ["b", "c"], "wrong_reliable": ["b"]}


def _round(totals, recall, open_s, rss):
    """A localize worker's result: per query, cold seconds all in the network, warm seconds (half
    as many) all in PnP."""
    stages = _script().STAGES
    per_query = [
        {
            "name": f"q{i}",
            "cold": {k: t if k in ("network", "total") else 0.0 for k in stages},
            "warm": {k: t / 2 if k in ("pnp", "total") else 0.0 for k in stages},
        }
        for i, t in enumerate(totals)
    ]
    return {"per_query": per_query, "recall": recall, "statuses": {"refined": len(totals)},
            "open_s": open_s, "peak_rss_mb": rss}  # fmt: skip


def test_fastest_round_takes_each_querys_fastest_seconds_and_flags_rounds_that_disagree():
    fastest_round = _script().fastest_round
    rounds = [
        _round([1.0, 4.0], [50.0] * 3, 0.3, 700.0),
        _round([2.0, 2.0], [50.0] * 3, 0.2, 720.0),
    ]
    merged = fastest_round(rounds)
    # query 0 from round 1, query 1 from round 2: the means of (1, 2), stage by stage
    assert merged["stages"]["cold"]["total"] == merged["stages"]["cold"]["network"] == 1.5
    assert merged["stages"]["warm"]["total"] == merged["stages"]["warm"]["pnp"] == 0.75
    assert merged["stages"]["warm"]["network"] == 0.0
    assert (merged["open_s"], merged["peak_rss_mb"], merged["rounds"]) == (0.2, 720.0, 2)
    assert merged["rounds_agree"] is True and merged["query_s_warm_by_round"] == [1.25, 1.0]
    rounds[1]["recall"] = [60.0, 50.0, 50.0]
    assert fastest_round(rounds)["rounds_agree"] is False


def test_the_json_report_has_the_required_keys(tmp_path):
    """A tiny city through every step, with a two-process build."""
    bench = _script()
    out = tmp_path / "report.json"
    bench.main(
        ["--sizes", "4,8", "--queries", "2", "--street-keyframes", "4", "--image-size", "128",
         "96", "--max-corners", "400", "--full-width-keyframes", "4", "--threads", "1",
         "--cache", str(tmp_path / "cache"), "--json", str(out), "--in-process",
         "--processes", "2", "--rounds", "2"]
    )  # fmt: skip
    report = json.loads(out.read_text())
    assert set(report) == {"full_width", "sizes"}
    assert set(report["full_width"]) == {"keyframes", "bytes_per_observation"}
    assert report["full_width"]["keyframes"] == 4
    keys = {"keyframes", "observations", "bytes_per_observation", "build_s_per_keyframe",
            "open_s", "query_s_warm", "query_s_cold", "peak_rss_mb", "recall",
            "build_s_per_keyframe_2proc", "build_2proc_identical"}  # fmt: skip
    assert [set(row) for row in report["sizes"]] == [keys, keys]
    assert [row["keyframes"] for row in report["sizes"]] == [4, 8]
    for row in report["sizes"]:
        assert row["observations"] > 0 and len(row["recall"]) == 3
        assert all(0.0 <= r <= 100.0 for r in row["recall"])
        # two ranks of `dran predict` built the one-process file byte for byte
        assert row["build_2proc_identical"] is True and row["build_s_per_keyframe_2proc"] > 0
    details = json.loads(out.with_suffix(".details.json").read_text())
    for size in details:
        # the localizations are deterministic: both rounds give the same statuses and recall
        assert size["rounds"] == 2 and size["rounds_agree"] is True
        assert len({q["name"] for q in size["per_query"]}) == 2
        assert all(q["warm"]["total"] > 0 for q in size["per_query"])
    # the full-width hypercolumns (2048 channels) take more bytes than the embedded model's
    assert (
        report["full_width"]["bytes_per_observation"] > report["sizes"][0]["bytes_per_observation"]
    )
