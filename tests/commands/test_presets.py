"""``--preset`` and ``preset:`` of ``dran localize``: the preset's localizer and map database
options reach the run, flags and config values override them, and the Aachen preset refuses to
run without its whitening file."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from dran_lightning.cli import main
from dran_lightning.commands.localize import command_parser
from dran_lightning.io.whitening_file import write_whitening_file
from dran_lightning.localization import DatabaseOptions, MapDatabase
from dran_lightning.localization.options import preset_database_options, preset_options

REQUIRED = ["--sfm", "s", "--images", "i", "--queries", "q", "--output", "o"]


def resolved(argv):
    return command_parser("localize").parse([*argv, *REQUIRED])


def database_values(args):
    assert DatabaseOptions(**args.database_options)
    return args.database_options


@pytest.mark.parametrize("name", ["reference", "reference-cmu", "reference-robotcar"])
def test_preset_flag_sets_localizer_and_database_options(name):
    args = resolved(["--preset", name])
    assert args.options == preset_options(name)
    database = database_values(args)
    assert {k: database[k] for k in preset_database_options(name)} == preset_database_options(name)


def test_flags_and_config_values_override_the_preset(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("preset: reference-aachen\noptions: {whitening_file: lw.pth, lm_iters: 40}\n")
    args = resolved(["--config", str(config), "--ratio-factor", "0.05", "--resize", "ours"])
    options = args.options
    expected = preset_options("reference-aachen", whitening_file="lw.pth", lm_iters=40,
                              ratio_factor=0.05)  # fmt: skip
    assert options == expected and (options.pad, options.pnp_backend) == (1, "opencv")
    assert database_values(args)["resize"] == "ours" and database_values(args)["multiscale"]


def test_print_config_of_a_preset_is_a_valid_config(tmp_path, capsys):
    with pytest.raises(SystemExit):
        resolved(["--preset", "reference", "--print_config"])
    values = yaml.safe_load(capsys.readouterr().out)
    assert values["preset"] == "reference" and values["options"]["pnp_backend"] == "opencv"
    printed = tmp_path / "printed.yaml"
    printed.write_text(yaml.safe_dump(values))
    again = resolved(["--config", str(printed)])
    assert again.options == preset_options("reference")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("bench")
    return export_scene(root / "b", seed=1, num_db=4, queries_per_condition=1,
                            image_size=(160, 120))  # fmt: skip


def localize_args(bench, out, *extra):
    return ["localize", "--sfm", str(bench.sfm), "--images", str(bench.images),
            "--queries", str(bench.queries), "--output", str(out),
            "--database", str(out.parent / "db.h5"), "--lm-iters", "2", *extra]  # fmt: skip


def test_localize_with_the_reference_preset(bench, tmp_path, capsys):
    out = tmp_path / "poses.txt"
    assert main(localize_args(bench, out, "--preset", "reference")) == 0
    text = capsys.readouterr().out
    assert "localized 2 / 2 queries" in text and out.is_file()
    database = MapDatabase(tmp_path / "db.h5")
    options = database.options
    assert (options.resize, options.point_set, options.multiscale, options.pad) == (
        "reference", "reference", True, 2,
    )  # fmt: skip
    database.close()


def test_aachen_without_or_with_a_wrong_whitening_file_is_one_line(bench, tmp_path, capsys):
    out = tmp_path / "poses.txt"
    assert main(localize_args(bench, out, "--preset", "reference-aachen")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs whitening_file (--whitening-file PATH)" in err
    missing = tmp_path / "sfm120k_whiten_ms.pth"
    args = localize_args(bench, out, "--preset", "reference-aachen", "--whitening-file", missing)
    assert main([str(a) for a in args]) == 2  # before the map database is built
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(missing) in err and not (tmp_path / "db.h5").exists()
    wrong = write_whitening_file(missing, np.zeros((7, 1)), np.eye(7))
    assert main([str(a) for a in args]) == 2
    last = capsys.readouterr().err.splitlines()[-1]  # after the database's progress bar
    assert f"{wrong}: the whitening takes 7-dimensional descriptors" in last
