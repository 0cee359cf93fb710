"""One error wrapper for every ``dran`` sub-command: one line naming the file and the problem,
exit status 2, the traceback only with ``--debug`` or ``DRAN_DEBUG=1``."""

from __future__ import annotations

import re

import pytest

from dran_lightning import cli
from tests.localization.helpers import make_reconstruction


def fails(capsys, *argv) -> str:
    """Run ``dran argv`` expecting status 2; returns the one line it printed on stderr."""
    assert cli.main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def inputs(tmp_path):
    sfm, _, _ = make_reconstruction(tmp_path, num_images=2, num_points=20)
    (tmp_path / "images").mkdir()
    queries = tmp_path / "queries.txt"
    queries.write_text("query/a.png PINHOLE 320 240 200 200 160 120\n")
    text = tmp_path / "notes.ckpt"
    text.write_text("these are my notes\n")
    return sfm, queries, text


def localize(tmp_path, sfm, queries, *extra):
    return ["localize", "--sfm", sfm, "--images", tmp_path / "images", "--queries", queries,
            "--output", tmp_path / "poses.txt", "--database", tmp_path / "db.h5",
            *extra]  # fmt: skip


def test_text_file_as_checkpoint(tmp_path, capsys, inputs):
    sfm, queries, text = inputs
    message = f"{text} is not a PyTorch checkpoint file (torch.load: "
    for argv in (
        localize(tmp_path, sfm, queries, "--checkpoint", text),
        ["export-weights", "--checkpoint", text, "--output", tmp_path / "out.tar"],
        ["extract", "--image", text, "--checkpoint", text, "--output", tmp_path / "o.npz"],
        ["import-weights", "--dran", text, "--output", tmp_path / "o.ckpt"],
    ):
        err = fails(capsys, *argv)
        assert err.startswith(f"dran {argv[0]}: error: ") and str(text) in err
        if argv[0] != "import-weights":  # which reads it with its own converter
            assert message in err, err


def test_weights_commands_report_without_traceback(tmp_path, capsys):
    err = fails(capsys, "import-weights", "--output", tmp_path / "o.ckpt")
    assert "needs at least one of --dran, --retrieval, --vgg" in err
    err = fails(
        capsys, "import-weights", "--vgg", tmp_path / "none.pth", "--output", tmp_path / "o"
    )
    assert f"checkpoint not found: {tmp_path / 'none.pth'}" in err
    err = fails(capsys, "extract", "--image", tmp_path / "none.png", "--output", tmp_path / "o")
    assert "image file not found" in err


@pytest.mark.parametrize(
    ("option", "message"),
    [(("--batch-size", "0"), "argument --batch-size: must be >= 1, got 0"),
     (("--batch-size", "two"), "argument --batch-size: expected an integer >= 1"),
     (("--device", "cuda:99"), r"argument --device: cuda:99: (this PyTorch build .* has no CUDA "
                               r"support|\d+ CUDA device\(s\) visible)"),
     (("--device", "gpu"), "argument --device: 'gpu' is not a torch device")],
)  # fmt: skip
def test_bad_options_are_usage_errors(tmp_path, capsys, inputs, option, message):
    sfm, queries, _ = inputs
    with pytest.raises(SystemExit) as exit_info:
        cli.main([str(a) for a in localize(tmp_path, sfm, queries, *option)])
    assert exit_info.value.code == 2
    assert re.search(message, capsys.readouterr().err)


def test_truncated_model_binary_queries_and_bad_config(tmp_path, capsys, inputs):
    sfm, queries, _ = inputs
    (sfm / "points3D.bin").write_bytes((sfm / "points3D.bin").read_bytes()[:1000])  # the issue
    err = fails(capsys, *localize(tmp_path, sfm, queries))
    assert re.search(rf"{sfm / 'points3D.bin'}: announces 20 points .* truncated", err), err
    png = tmp_path / "image.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR")
    assert f"{png}: not a UTF-8 text file" in fails(capsys, *localize(tmp_path, sfm, png))
    config = tmp_path / "bad.yaml"
    config.write_text("trainer:\n  max_steps: [1\nmodel: {\n")
    err = fails(capsys, "fit", "--config", config)
    assert f'{config}: not valid YAML: while parsing a flow sequence in "{config}", line 2' in err


def test_evaluate_thresholds_and_names(tmp_path, capsys):
    gt, poses = tmp_path / "gt.txt", tmp_path / "poses.txt"
    gt.write_text("query/a.png 1 0 0 0 0 0 0\n")
    poses.write_text("a.png 1 0 0 0 0 0 0\n")
    err = fails(capsys, "evaluate", "--gt", gt, "--poses", poses)
    assert "none of the 1 estimated poses has a name of the ground truth" in err
    poses.write_text("query/a.png 1 0 0 0 0 0 0\n")
    for bad in ("nan,5", "0.25,inf", "-1,2", "1;2"):
        err = fails(capsys, "evaluate", "--gt", gt, "--poses", poses, f"--thresholds={bad}")
        assert f"--thresholds: {bad!r} is not METERS,DEGREES with two finite positive" in err
    assert cli.main(["evaluate", "--gt", str(gt), "--poses", str(poses)]) == 0


def test_debug_shows_the_traceback(tmp_path, capsys, monkeypatch, inputs):
    _, _, text = inputs
    argv = ["export-weights", "--checkpoint", str(text), "--output", str(tmp_path / "o")]
    with pytest.raises(ValueError, match="is not a PyTorch checkpoint file"):
        cli.main([*argv, "--debug"])
    with pytest.raises(ValueError, match="is not a PyTorch checkpoint file"):
        cli.main(["--debug", *argv])
    monkeypatch.setenv("DRAN_DEBUG", "1")
    with pytest.raises(ValueError, match="is not a PyTorch checkpoint file"):
        cli.main(argv)
    monkeypatch.setenv("DRAN_DEBUG", "0")
    assert cli.main(argv) == 2


def test_unexpected_errors_and_interrupts(capsys, monkeypatch):
    from dran_lightning.commands import localize

    def broken(args):
        raise KeyError(101)

    monkeypatch.setattr(localize, "run_evaluate", broken)
    err = fails(capsys, "evaluate", "--gt", "a", "--poses", "b")
    assert err == "dran evaluate: error: KeyError: 101 (unexpected: rerun with --debug for the " \
        "traceback)\n"  # fmt: skip

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(localize, "run_evaluate", interrupted)
    assert cli.main(["evaluate", "--gt", "a", "--poses", "b"]) == 130
    assert capsys.readouterr().err == "dran evaluate: interrupted\n"
