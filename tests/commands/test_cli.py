import warnings

import pytest

from dran_lightning.cli import build_parser
from dran_lightning.commands.lightning import (
    packaged_config,
    resolve_config_paths,
    run_lightning_cli,
)


def test_help_lists_the_lightning_subcommands(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    text = capsys.readouterr().out
    for name in ("fit", "validate", "test", "predict", "localize", "demo"):
        assert f"    {name} " in text, name


def test_shipped_configs_are_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = packaged_config("synthetic_localization.yaml")
    assert shipped is not None and shipped.is_file()
    assert packaged_config("synthetic_localization") == shipped
    assert packaged_config("configs/synthetic_localization.yaml") == shipped
    assert packaged_config("no_such_config.yaml") is None
    args = ["fit", "--config", "synthetic_localization.yaml", "-c", "mine.yaml"]
    assert resolve_config_paths(args) == ["fit", "--config", str(shipped), "-c", "mine.yaml"]
    (tmp_path / "synthetic_localization.yaml").write_text("{}")  # a local file wins
    assert resolve_config_paths(["--config=synthetic_localization.yaml"]) == [
        "--config=synthetic_localization.yaml"
    ]


def test_lightning_cli_does_not_warn_about_our_arguments(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["dran", "fit", "--config", "x"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_lightning_cli(
            ["--config", "synthetic_retrieval.yaml", "--trainer.logger=false",
             f"--trainer.default_root_dir={tmp_path}", "--model.init_args.init_from=null"],
            run=False,
        )  # fmt: skip
    messages = [str(w.message) for w in caught]
    assert not [m for m in messages if "sys.argv" in m or "deprecated in v4" in m], messages
