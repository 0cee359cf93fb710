"""Bad input to ``dran localize`` costs neither the previous results nor a map database build:
every input is checked first (exit status 2, nothing written), and the exit status of a run says
whether every query could be attempted (``runs.EXIT_STATUSES``)."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from dran_lightning.cli import main
from dran_lightning.io.checkpoint import save_dran
from dran_lightning.io.lists import read_query_list, write_query_list
from dran_lightning.localization import LocalizerOptions
from dran_lightning.models import DRAN


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("bad_input")
    paths = export_scene(root / "b", seed=5, num_db=4, queries_per_condition=1,
                             image_size=(160, 120))  # fmt: skip
    torch.manual_seed(0)
    save_dran(DRAN(width=0.125), root / "tiny.ckpt")
    return paths, root


def localize(paths, root, out: Path, *extra, database=None):
    return ["localize", "--sfm", str(paths.sfm), "--images", str(paths.images),
            "--queries", str(paths.queries), "--output", str(out / "keep.txt"),
            "--log", str(out / "keep.jsonl"), "--checkpoint", str(root / "tiny.ckpt"),
            "--database", str(database or root / "db.h5"), "--lm-iters", "2",
            "--num-candidates", "2", *[str(e) for e in extra]]  # fmt: skip


@pytest.fixture(scope="module")
def kept(bench):
    """The outputs of a good run, and their bytes."""
    paths, root = bench
    out = root / "kept"
    assert main(localize(paths, root, out)) == 0
    files = sorted(out.iterdir())
    assert [f.name for f in files] == ["keep.jsonl", "keep.txt"]
    return out, {f: f.read_bytes() for f in files}


def fails(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_input_errors_leave_the_outputs_and_build_nothing(bench, kept, tmp_path, capsys):
    paths, root = bench
    out, before = kept
    names = [e.name for e in read_query_list(paths.queries)]
    never = tmp_path / "never.h5"  # a database that a late check would build first
    pairs, priors = tmp_path / "pairs.txt", tmp_path / "priors.txt"
    pairs.write_text(f"{names[0]} db/0000.png\n{names[0]} db/0042.png\n")
    err = fails(capsys, localize(paths, root, out, "--pairs", pairs, database=never))
    assert f"{pairs} names 1 images that are not in the map" in err and "db/0042.png" in err
    pairs.write_text("query/other.png db/0000.png\n")
    err = fails(capsys, localize(paths, root, out, "--pairs", pairs, database=never))
    assert f"{pairs} names none of the {len(names)} listed queries" in err
    priors.write_text("query/other.png 1 0 0 0 0 0 0\n")
    err = fails(capsys, localize(paths, root, out, "--prior-poses", priors, database=never))
    assert f"{priors} names none of the {len(names)} listed queries" in err
    priors.write_text(f"{names[0]} 1 0 0 0 0 0\n")
    err = fails(capsys, localize(paths, root, out, "--prior-poses", priors, database=never))
    assert f"{priors}:1: expected 'name qw qx qy qz tx ty tz'" in err
    err = fails(capsys, localize(paths, root, out, "--query-images", tmp_path / "nonexistent",
                                 database=never))  # fmt: skip
    assert f"--query-images {tmp_path / 'nonexistent'} does not exist" in err
    assert not never.exists()
    assert {f: f.read_bytes() for f in before} == before
    assert sorted(f.name for f in out.iterdir()) == ["keep.jsonl", "keep.txt"]


def test_a_truncated_model_leaves_the_outputs(bench, kept, tmp_path, capsys):
    paths, root = bench
    out, before = kept
    sfm = tmp_path / "sfm"
    shutil.copytree(paths.sfm, sfm)
    data = (sfm / "points3D.bin").read_bytes()
    (sfm / "points3D.bin").write_bytes(data[: len(data) // 2])
    argv = localize(paths, root, out, database=tmp_path / "db.h5")
    argv[argv.index("--sfm") + 1] = str(sfm)
    assert "points3D.bin" in fails(capsys, argv)
    assert {f: f.read_bytes() for f in before} == before


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--ratio-factor", "nan", 'Parser key "options.ratio_factor"'),
     ("--pnp-max-error", "nan", 'Parser key "options.pnp_max_error"'),
     ("--options.ratio", "inf", 'Parser key "options.ratio"')],
)  # fmt: skip
def test_non_finite_options_are_usage_errors(bench, tmp_path, capsys, flag, value, message):
    paths, root = bench
    with pytest.raises(SystemExit) as exit_info:
        main(localize(paths, root, tmp_path, flag, value))
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_options_out_of_range_fail_before_anything_runs(bench, tmp_path, capsys):
    paths, root = bench
    config = tmp_path / "c.yaml"
    config.write_text("options: {ratio_factor: .nan}\n")
    never = tmp_path / "never.h5"
    err = fails(capsys, localize(paths, root, tmp_path, "--config", config, database=never))
    assert "ratio_factor must be a finite number, got nan" in err
    for flag, value, message in (
        ("--ratio-factor", "2", "ratio_factor must be in (0, 1], got 2.0"),
        ("--pnp-max-error", "-1", "pnp_max_error must be > 0, got -1.0"),
        ("--pnp-min-inlier-ratio", "1.5", "pnp_min_inlier_ratio must be in [0, 1], got 1.5"),
    ):
        assert message in fails(capsys, localize(paths, root, tmp_path, flag, value,
                                                 database=never))  # fmt: skip
    assert not never.exists() and not list(tmp_path.glob("keep*"))


@pytest.mark.parametrize(
    ("values", "message"),
    [({"ratio_factor": float("nan")}, "ratio_factor must be a finite number, got nan"),
     ({"pnp_max_error": float("inf")}, "pnp_max_error must be a finite number, got inf"),
     ({"ratio": 0.0}, r"ratio must be in \(0, 1\], got 0.0"),
     ({"lm_damping": -0.1}, "lm_damping must be >= 0, got -0.1"),
     ({"lm_iters": 2.5}, "lm_iters must be an integer, got 2.5"),
     ({"light_points": 0}, "light_points must be >= 1, got 0"),
     ({"pad": -1}, "pad must be >= 0, got -1")],
)  # fmt: skip
def test_localizer_options_are_checked_at_construction(values, message):
    with pytest.raises(ValueError, match=message):
        LocalizerOptions(**values)
    assert LocalizerOptions(pad=None, lm_damping=None).pad is None


def test_exit_status_when_queries_cannot_be_attempted(bench, tmp_path, capsys):
    paths, root = bench
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(localize(paths, root, tmp_path, "--query-images", empty)) == 4
    err = capsys.readouterr().err
    assert "2 of 2 queries could not be attempted" in err
    log = [json.loads(line) for line in (tmp_path / "keep.jsonl").read_text().splitlines()]
    assert [r["status"] for r in log] == ["failed", "failed"]
    assert all("image file not found" in r["message"] for r in log)


def test_names_outside_the_image_root_are_refused_unless_allowed(bench, tmp_path, capsys):
    paths, root = bench
    entry = read_query_list(paths.queries)[0]
    outside = paths.images.parent / "outside.png"  # beside the image root
    shutil.copy(paths.images / entry.name, outside)
    name = "../outside.png"
    queries = tmp_path / "queries.txt"
    write_query_list(queries, [type(entry)(name, *list(vars(entry).values())[1:])])
    argv = localize(paths, root, tmp_path / "out")
    argv[argv.index("--queries") + 1] = str(queries)
    err = fails(capsys, argv)
    assert f"{queries}:1: {name!r} is a name that climbs above the image root" in err
    assert not (tmp_path / "out").exists()
    assert main([*argv, "--allow-names-outside-root"]) == 0
    log = json.loads((tmp_path / "out" / "keep.jsonl").read_text())
    assert log["name"] == name and log["status"] != "failed"


def test_resume_on_a_damaged_log_names_the_file_and_line(bench, kept, tmp_path, capsys):
    paths, root = bench
    out, _ = kept
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    log = copy / "keep.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    log.write_text(lines[0] + "{broken\n")
    err = fails(capsys, localize(paths, root, copy, "--resume", database=tmp_path / "never.h5"))
    assert f"{log}:2: not a JSON record (Expecting property name" in err
    assert not (tmp_path / "never.h5").exists()
    assert log.read_text() == lines[0] + "{broken\n"


def test_the_help_documents_the_exit_statuses(capsys):
    with pytest.raises(SystemExit):
        main(["localize", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "exit status: 0: every query was attempted" in text
    assert "2: bad input, found before the first query: nothing was written" in text
    assert "3: some queries could not be attempted" in text and "4: no query could be" in text
