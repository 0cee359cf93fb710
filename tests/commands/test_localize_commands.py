import json
import re

import pytest
import torch

from dran_lightning.cli import main
from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.lists import read_poses
from dran_lightning.models import DRAN


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("bench")
    paths = export_scene(root / "b", seed=1, num_db=4, queries_per_condition=1,
                             image_size=(160, 120))  # fmt: skip
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), root / "tiny.ckpt")
    return paths, root / "tiny.ckpt"


def localize_args(paths, ckpt, out, *extra):
    return ["localize", "--sfm", str(paths.sfm), "--images", str(paths.images),
            "--queries", str(paths.queries), "--output", str(out), "--checkpoint", str(ckpt),
            "--database", str(out.parent / "db.h5"), "--lm-iters", "2", *extra]  # fmt: skip


def test_localize_then_evaluate(bench, tmp_path, capsys):
    paths, ckpt = bench
    out, log = tmp_path / "poses.txt", tmp_path / "log.jsonl"
    queries = paths.queries.read_text().splitlines()
    # one query image is missing: it is reported failed, the run goes on, and its exit status
    # 3 says that a query could not be attempted
    missing = queries[0].split()[0]
    (paths.images / missing).rename(tmp_path / "moved.png")
    try:
        assert main(localize_args(paths, ckpt, out, "--batch-size", "2", "--log", str(log))) == 3
    finally:
        (tmp_path / "moved.png").rename(paths.images / missing)
    text = capsys.readouterr().out
    assert re.search(r"localized 1 / 2 queries \(refined \d, pnp_only \d, retrieval_only \d, "
                     r"prior_only 0, failed 1\)", text)  # fmt: skip
    assert f"failed {missing}: image file not found" in text
    poses = read_poses(out)
    assert list(poses) == [q.split()[0] for q in queries[1:]]
    assert all(q[0] >= 0 for q, _ in poses.values())

    assert main(["evaluate", "--gt", str(paths.gt_poses), "--poses", str(out)]) == 0
    table = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in table.splitlines()[2:]}
    assert set(rows) == {"all", "query/day", "query/night"}
    assert rows["all"][1] == "2"  # the missing query counts as a failure
    assert rows[missing.rsplit("/", 1)[0]][2] == "0.0%"

    records = [json.loads(line) for line in log.read_text().splitlines()]
    located = next(r for r in records if r["status"] != "failed")
    assert {"covariance", "confidence", "reliable", "reliability"} <= set(located)
    assert located["confidence"]["num_matches"] == located["num_matches"]
    failed = next(r for r in records if r["status"] == "failed")
    assert failed["reliable"] is False and failed["confidence"] is None
    args = ["evaluate", "--gt", str(paths.gt_poses), "--poses", str(out), "--log", str(log)]
    assert main(args) == 0
    reliable = capsys.readouterr().out.split("reliable queries of")[1].splitlines()
    rows = {line.split()[0]: line.split() for line in reliable[2:]}
    assert set(rows) == {"all", "query/day", "query/night"}
    assert rows["all"][1] == f"{sum(r['reliable'] for r in records)}/2"


def test_evaluate_reports_the_reliable_subset_of_a_log(tmp_path, capsys):
    identity, far = "1 0 0 0 0 0 0", "1 0 0 0 3 0 0"
    names = [f"query/{c}/{i}.png" for c in ("day", "night") for i in range(2)]
    gt, poses = tmp_path / "gt.txt", tmp_path / "poses.txt"
    gt.write_text("".join(f"{n} {identity}\n" for n in names))
    poses.write_text("".join(f"{n} {far if n.endswith('1.png') else identity}\n" for n in names))
    log = tmp_path / "log.jsonl"
    reliable = {"query/day/0.png", "query/day/1.png", "query/night/0.png"}
    log.write_text("".join(json.dumps({"name": n, "reliable": n in reliable}) + "\n"
                           for n in names))  # fmt: skip
    assert main(["evaluate", "--gt", str(gt), "--poses", str(poses), "--log", str(log)]) == 0
    table = capsys.readouterr().out.split("reliable queries of")[1].splitlines()
    rows = {line.split()[0]: line.split() for line in table[2:]}
    # day: both kept, one correct; night: the correct one kept, the wrong one not
    assert rows["query/day"][1:5] == ["2/2", "100%", "50.0%", "/"]
    assert rows["query/night"][1:5] == ["1/2", "50%", "100.0%", "/"]
    assert rows["all"][1:5] == ["3/4", "75%", "66.7%", "/"]
    assert rows["all"][5] == "100.0%"  # both correct queries were kept

    log.write_text('{"name": "query/day/0.png"}\n')
    assert main(["evaluate", "--gt", str(gt), "--poses", str(poses), "--log", str(log)]) == 2
    assert f"{log}, line 1: not a dran localize log record" in capsys.readouterr().err


def test_bad_inputs_give_clear_errors(bench, tmp_path, capsys):
    paths, ckpt = bench
    out = tmp_path / "poses.txt"
    bad_list = tmp_path / "q.txt"
    bad_list.write_text(paths.queries.read_text().splitlines()[0] + "\nquery/x.png PINHOLE 160\n")
    args = localize_args(paths, ckpt, out)
    args[args.index("--queries") + 1] = str(bad_list)
    assert main(args) == 2
    assert f"{bad_list}:2: expected 'name MODEL W H params" in capsys.readouterr().err

    wrong = tmp_path / "wrong.ckpt"
    torch.save({"epoch": 3, "weights": torch.zeros(2)}, wrong)
    assert main(localize_args(paths, wrong, out)) == 2
    assert "is not a dran_lightning checkpoint" in capsys.readouterr().err

    assert main(localize_args(paths, ckpt, out)) == 0  # builds tmp_path/db.h5
    capsys.readouterr()
    torch.manual_seed(1)
    other = tmp_path / "other.ckpt"
    save_dran(DRAN(width=0.125), other)
    assert main(localize_args(paths, other, out)) == 2
    assert "built with other network weights" in capsys.readouterr().err
    assert main(localize_args(paths, other, out, "--rebuild-database")) == 0

    assert main(["evaluate", "--gt", str(tmp_path / "none.txt"), "--poses", str(out)]) == 2
    assert "list file not found" in capsys.readouterr().err


def test_demo_runs_end_to_end(tmp_path, capsys):
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), tmp_path / "tiny.ckpt")
    args = ["demo", "--output", str(tmp_path / "demo"), "--checkpoint", str(tmp_path / "tiny.ckpt"),
            "--num-db", "4", "--queries-per-condition", "1", "--image-size", "160", "120",
            "--lm-iters", "2", "--num-candidates", "2"]  # fmt: skip
    assert main(args) == 0
    text = capsys.readouterr().out
    for title in ("R+P+A", "R+A", "R+P"):
        assert f"== {title}: localized 2 / 2" in text
        assert (tmp_path / "demo" / f"poses_{title}.txt").is_file()
    pictures = tmp_path / "demo" / "pictures"
    for kind in ("queries", "features"):
        assert sorted(p.name for p in (pictures / kind).iterdir()) == [
            "query__day__0000.png", "query__night__0000.png"
        ]  # fmt: skip
    assert (pictures / "map_3d.png").is_file()


def test_demo_keeps_its_database_and_replaces_one_of_other_weights(tmp_path, capsys):
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), tmp_path / "a.ckpt")
    save_dran(DRAN(width=0.125), tmp_path / "b.ckpt")  # other random weights
    database = tmp_path / "demo" / "database.h5"

    def demo(checkpoint: str) -> str:
        args = ["demo", "--output", str(tmp_path / "demo"),
                "--checkpoint", str(tmp_path / checkpoint),
                "--num-db", "4", "--queries-per-condition", "1", "--image-size", "160", "120",
                "--lm-iters", "2", "--num-candidates", "2"]  # fmt: skip
        assert main(args) == 0
        return capsys.readouterr().out

    assert "rebuilds its own database" not in demo("a.ckpt")
    built = database.stat().st_mtime_ns
    assert "rebuilds its own database" not in demo("a.ckpt")
    assert database.stat().st_mtime_ns == built  # the same weights: the kept file is used
    text = demo("b.ckpt")
    assert "built with other network weights" in text and "rebuilds its own database" in text
    assert database.stat().st_mtime_ns != built
