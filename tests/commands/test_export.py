"""The export command: the recipe (training stages) recorded with the weights."""

import pytest
import torch

from dran_lightning.commands.export import main as export_main
from dran_lightning.commands.export import stage_record, stage_records
from dran_lightning.io.checkpoint import load_dran, save_dran
from dran_lightning.io.colmap import read_model
from dran_lightning.models import DRAN


def _run_checkpoint(path, steps: int, data: dict) -> None:
    """The fields of a Lightning training checkpoint that `stage_record` reads."""
    torch.save(
        {
            "global_step": steps,
            "state_dict": {},
            "hyper_parameters": {
                "_class_path": "dran_lightning.lit.DRANLocalizationModule",
                "_instantiator": "pytorch_lightning.cli.instantiate_module",
                "lr": 3e-4,
                "network": {"width": 0.125, "num_iters": 2},
            },
            "datamodule_hyper_parameters": {"_instantiator": "x", **data},
        },
        path,
    )


def test_export_records_each_stage_of_the_recipe(tmp_path):
    from dran_lightning.world import export_scene

    bench = export_scene(tmp_path / "b", num_db=4, queries_per_condition=0,
                             image_size=(96, 64))  # fmt: skip
    _run_checkpoint(tmp_path / "one.ckpt", 40, {"_class_path": "Synthetic", "textures": "photos"})
    colmap = {"_class_path": "Colmap", "sfm": str(bench.sfm), "images": str(bench.images)}
    _run_checkpoint(tmp_path / "two.ckpt", 7, colmap)
    save_dran(DRAN(width=0.125), tmp_path / "source.ckpt")

    export_main([str(tmp_path / "source.ckpt"), str(tmp_path / "out.ckpt"), "--half",
                 "--description", "the recipe", "--stage", str(tmp_path / "one.ckpt"),
                 "--stage", str(tmp_path / "two.ckpt")])  # fmt: skip
    out = torch.load(tmp_path / "out.ckpt", weights_only=True)
    assert out["dran_lightning"]["source"] == "the recipe"
    first, second = out["hyper_parameters"]["training"]
    assert (first["steps"], second["steps"]) == (40, 7)
    assert first["model"] == {
        "_class_path": "dran_lightning.lit.DRANLocalizationModule",
        "lr": 3e-4,
        "network": {"width": 0.125, "num_iters": 2},
    }
    assert first["data"] == {"_class_path": "Synthetic", "textures": "photos"}
    assert "map" not in first
    points = len(read_model(bench.sfm).points3D)
    assert points > 0 and second["map"] == {"images": 4, "points3D": points}
    model = load_dran(tmp_path / "out.ckpt")
    assert model.extractor.config["width"] == 0.125


def test_an_export_given_as_a_stage_stands_for_the_stages_it_records(tmp_path):
    _run_checkpoint(tmp_path / "one.ckpt", 40, {"_class_path": "Photos"})
    _run_checkpoint(tmp_path / "two.ckpt", 30, {"_class_path": "Retrieval"})
    _run_checkpoint(tmp_path / "three.ckpt", 20, {"_class_path": "Procedural"})
    save_dran(DRAN(width=0.125), tmp_path / "source.ckpt")
    export_main([str(tmp_path / "source.ckpt"), str(tmp_path / "stages12.ckpt"), "--stage",
                 str(tmp_path / "one.ckpt"), "--stage", str(tmp_path / "two.ckpt")])  # fmt: skip
    stages = ["--stage", str(tmp_path / "stages12.ckpt"), "--stage", str(tmp_path / "three.ckpt")]
    export_main([str(tmp_path / "source.ckpt"), str(tmp_path / "out.ckpt"), *stages])
    records = torch.load(tmp_path / "out.ckpt", weights_only=True)["hyper_parameters"]["training"]
    assert [(r["steps"], r["data"]["_class_path"]) for r in records] == [
        (40, "Photos"), (30, "Retrieval"), (20, "Procedural"),
    ]  # fmt: skip
    with pytest.raises(ValueError, match=r"source\.ckpt is an exported checkpoint that records no"):
        export_main([str(tmp_path / "source.ckpt"), str(tmp_path / "x.ckpt"), "--stage",
                     str(tmp_path / "source.ckpt")])  # fmt: skip


def test_a_stage_that_is_not_a_training_checkpoint_is_named(tmp_path):
    save_dran(DRAN(width=0.125), tmp_path / "dran.ckpt")
    with pytest.raises(ValueError, match=r"dran\.ckpt is not a Lightning training checkpoint"):
        stage_record(tmp_path / "dran.ckpt", torch.load(tmp_path / "dran.ckpt", weights_only=True))
    with pytest.raises(FileNotFoundError, match=r"training checkpoint not found: .*none\.ckpt"):
        stage_records(tmp_path / "none.ckpt")


def test_export_records_the_localizer_options_or_keeps_the_sources(tmp_path):
    from dran_lightning.io.checkpoint import read_localizer_options

    source = save_dran(DRAN(width=0.125), tmp_path / "s.ckpt", localizer_options={"lm_iters": 9})
    export_main([str(source), str(tmp_path / "kept.ckpt")])
    assert read_localizer_options(tmp_path / "kept.ckpt") == {"lm_iters": 9}
    export_main([str(source), str(tmp_path / "new.ckpt"), "--localizer-options",
                 "{lm_damping: 0.0, lm_iters: 50}"])  # fmt: skip
    assert read_localizer_options(tmp_path / "new.ckpt") == {"lm_damping": 0.0, "lm_iters": 50}
    assert read_localizer_options(save_dran(DRAN(width=0.125), tmp_path / "none.ckpt")) == {}
    with pytest.raises(
        ValueError, match=r"invalid localizer options \{'lm_iters': 0\}: lm_iters must"
    ):
        export_main([str(source), str(tmp_path / "bad.ckpt"), "--localizer-options",
                     "{lm_iters: 0}"])  # fmt: skip
    with pytest.raises(SystemExit):  # argparse: not a mapping
        export_main([str(source), str(tmp_path / "bad.ckpt"), "--localizer-options", "50"])
    assert not (tmp_path / "bad.ckpt").exists()
