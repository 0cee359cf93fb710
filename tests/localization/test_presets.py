"""The presets (``options.PRESETS``) and the options they set, wired through the pipeline: each
reference choice as docs/reference.md says (§4.1, 4.2, 8.1-8.3), and ``reference`` changing
nothing of the network or the LM."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dran_lightning.geometry import Camera
from dran_lightning.io.checkpoint import reference_localization, save_dran
from dran_lightning.io.images import read_image
from dran_lightning.io.whitening_file import write_whitening_file
from dran_lightning.localization import (
    PRESETS,
    DatabaseOptions,
    Localizer,
    LocalizerOptions,
    preset_options,
)
from dran_lightning.localization import pnp as pnp_module
from dran_lightning.localization.database import Keyframe, MapDatabase
from dran_lightning.localization.features import match_pixels, prepare_image
from dran_lightning.localization.options import preset_database_options
from dran_lightning.localization.refine import refine_pose
from dran_lightning.localization.rerank import candidate_matches, pnp_threshold
from dran_lightning.models import DRAN, MULTISCALE, apply_whitening, fit_pca_lw, fit_pca_whitening
from dran_lightning.models.retrieval import regional_descriptor
from dran_lightning.optim import coarse_to_fine
from tests.optim.problems import make_levels, perturb

#: The reference's settings, transcribed from docs/reference.md: §4.1 (num_dbs 5), 4.2 steps 6-8
#: (ratio 0.9 on raw cosines, k = int(factor h w); pixel a r + r / 2; OpenCV P3P, 12 px at the
#: working resolution, more than 12 matches, at least 5 inliers), 4.2 step 3 (the winner's features
#: only), 4.2 steps 3-4 (points valid in the hypercolumn matched, those valid at the 3 levels
#: refined), 8.1 (scales 1, 1/sqrt 2, 1/2; PCA whitening for CMU and RobotCar, the Lw file for
#: Aachen; top 50 / 10 / 20), 8.2 (factor, pad, iterations), 8.3 step 4 (linear resize above 1024,
#: no crop), 4.1 (min_track_length 3).
COMMON = {
    "num_candidates": 5,
    "retrieval_shortlist": 0,  # §4.1: the first 5 retrieved, in retrieval order
    "ratio": 0.9,
    "center_hypercolumns": False,
    "unique_cells": False,
    "match_pixel": "reference",
    "match_order": "reference",  # §4.1: the candidates' points by first appearance
    "pnp_backend": "opencv",
    "pnp_max_error": 12.0,
    "pnp_scale_error": False,
    "pnp_min_matches": 13,
    "pnp_min_inliers": 5,
    "pnp_min_inlier_ratio": 0.0,
    "refine_candidates": 1,
    "fallback_candidates": None,  # §4.2: without a PnP success, every candidate's observations
    "lm_damping": None,
    "whitening_shrinkage": 0.0,  # §8.1: pcawhitenlearn's plain eigenvalues
}
COMMON_DATABASE = {
    "resize": "reference",
    "resize_max": 1024,
    "point_set": "reference",
    "descriptor": "global",  # §2.4: the GeM of conv5
    "multiscale": True,
    "min_track_length": 3,
    "storage": "exact",  # the float32 samples, as the reference computes them
}
SPEC = {
    "reference-cmu": {"ratio_factor": 0.12, "pad": 2, "lm_iters": 100, "whitening": "pca",
                      "retrieval_top_k": 10},
    "reference-robotcar": {"ratio_factor": 0.006, "pad": 2, "lm_iters": 100, "whitening": "pca",
                           "retrieval_top_k": 20},
    "reference-aachen": {"ratio_factor": 0.12, "pad": 1, "lm_iters": 150, "whitening": "file",
                         "retrieval_top_k": 50},
}  # fmt: skip


def options_of(name: str, **changes) -> dict:
    return dataclasses.asdict(preset_options(name, **changes))


@pytest.mark.parametrize("name", sorted(SPEC))
def test_each_reference_preset_sets_the_spec_values(name):
    extra = {"whitening_file": "sfm120k_whiten_ms.pth"} if name == "reference-aachen" else {}
    options = options_of(name, **extra)
    for field, value in {**COMMON, **SPEC[name]}.items():
        assert options[field] == value, field
    assert preset_database_options(name) == COMMON_DATABASE
    # the rest is ours: the mode, the compute dtype, the matching's exactness knobs
    untouched = set(options) - set(COMMON) - set(SPEC[name]) - set(extra)
    defaults = dataclasses.asdict(LocalizerOptions())
    assert {f: options[f] for f in untouched} == {f: defaults[f] for f in untouched}


def test_reference_is_cmu_ours_is_the_defaults_and_every_key_is_a_field():
    assert PRESETS["reference"] == PRESETS["reference-cmu"]
    assert preset_options("ours") == LocalizerOptions()
    assert preset_database_options("ours") == {}
    fields = set(LocalizerOptions.__dataclass_fields__) | {
        f.name for f in dataclasses.fields(DatabaseOptions) if f.name not in DatabaseOptions.DERIVED
    }
    for name, values in PRESETS.items():
        assert set(values) <= fields, name
    with pytest.raises(ValueError, match="unknown preset 'cirtorch'"):
        preset_options("cirtorch")


def test_aachen_refuses_without_its_whitening_file():
    with pytest.raises(ValueError, match=r"whitening_file \(--whitening-file PATH\).*Aachen"):
        preset_options("reference-aachen")
    with pytest.raises(ValueError, match="read only with whitening 'file'"):
        preset_options("reference-cmu", whitening_file="sfm120k_whiten_ms.pth")
    assert preset_options("reference-aachen", whitening_file="lw.pth").whitening_file == "lw.pth"


def test_our_defaults_where_they_differ():
    ours = LocalizerOptions()
    assert (ours.ratio_factor, ours.center_hypercolumns, ours.unique_cells) == (0.003, True, True)
    assert (ours.match_pixel, ours.pnp_backend, ours.pnp_scale_error) == (
        "center",
        "pycolmap",
        True,
    )
    assert (ours.pad, ours.whitening, ours.whitening_shrinkage) == (None, "auto", 0.3)
    assert (ours.retrieval_shortlist, ours.fallback_candidates) == (50, 1)
    db = DatabaseOptions()
    assert (db.resize, db.point_set, db.descriptor, db.multiscale) == (
        "ours",
        "ours",
        "regions",
        False,
    )
    with pytest.raises(ValueError, match="multiscale averages the 'global' descriptor"):
        DatabaseOptions(multiscale=True)


def test_the_threshold_is_scaled_only_when_asked():
    camera = Camera.from_model("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    assert pnp_threshold(LocalizerOptions(), camera) == pytest.approx(12.0 * 640 / 1024)
    assert pnp_threshold(preset_options("reference"), camera) == 12.0


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    return save_dran(DRAN(width=0.125, pad=3), path)


def test_the_pad_follows_the_option_then_the_checkpoint_settings_then_training(tmp_path):
    model = DRAN(width=0.125, pad=3)
    plain = save_dran(model, tmp_path / "plain.ckpt")
    aachen = save_dran(model, tmp_path / "aachen.ckpt", reference_localization("aachen", 3))
    cases = [(plain, {}, 3), (aachen, {}, 1), (aachen, {"pad": 4}, 4), (plain, {"pad": 0}, 0)]
    for path, options, pad in cases:
        loc = Localizer.from_checkpoint(path, **options)
        assert loc.pad == pad and loc.database_options().pad == pad
        assert [o.pad for o in loc.optimizers] == [pad] * 3
        assert loc.model.pad == 3  # the network keeps its training pad
    assert Localizer.from_checkpoint(aachen, preset="reference").pad == 2  # CMU's
    lw = write_whitening_file(tmp_path / "lw.pth", np.zeros((64, 1)), np.eye(64))
    loc = Localizer.from_checkpoint(aachen, preset="reference-aachen", whitening_file=str(lw))
    assert loc.pad == 1 and loc.optimizers[0].num_iters == 150
    with pytest.raises(TypeError, match="unknown options"):
        Localizer.from_checkpoint(plain, hypercolumn="light")


def query_image(model, images, i):
    name = model.image_names[i]
    camera = Camera(torch.from_numpy(model.cameras[i]), model.camera_models[i])
    return name, read_image(images / name), camera


@pytest.fixture(scope="module")
def two_presets(tmp_path_factory, tiny_checkpoint):
    """Ours and the reference on the same 4-keyframe map with the same tiny random DRAN."""
    from dran_lightning.io.colmap import read_model
    from tests.localization.helpers import make_reconstruction, write_images

    root = tmp_path_factory.mktemp("presets")
    sfm, _, _ = make_reconstruction(root, num_images=4, num_points=300, size=(320, 240))
    model = read_model(sfm)
    write_images(root / "images", list(model.image_names), (320, 240))
    # ours with the reference's exact storage: the tests compare the presets' other choices
    ours = Localizer.from_checkpoint(tiny_checkpoint, pad=2, num_candidates=3, storage="exact")
    reference = Localizer.from_checkpoint(tiny_checkpoint, preset="reference", num_candidates=3)
    for name, loc in (("ours", ours), ("reference", reference)):
        loc.load_map(sfm, root / "images", root / f"{name}.h5", progress=False)
    return ours, reference, model, root / "images"


def test_reference_changes_nothing_of_the_network(two_presets):
    ours, reference, model, images = two_presets
    assert ours.model.state_dict().keys() == reference.model.state_dict().keys()
    for key, value in ours.model.state_dict().items():
        assert torch.equal(value, reference.model.state_dict()[key]), key
    _, image, camera = query_image(model, images, 1)
    # 320x240 is below 1024 and a multiple of 16: both resizes give the same network input
    ours_input = ours._prepare_image(image, camera)[0]
    reference_input = reference._prepare_image(image, camera)[0]
    assert torch.equal(ours_input, reference_input)
    a, b = ours._network(ours_input[None])[0], reference._network(reference_input[None])[0]
    assert torch.equal(a.hypercolumn, b.hypercolumn)
    for x, y in zip(a.features + a.confidences, b.features + b.confidences):
        assert torch.equal(x, y)
    # retrieval differs: ours the hypercolumn's quarters, the reference's the GeM of conv5 as
    # the mean of three scales (docs/reference.md §8.1)
    net = reference.model.extractor
    with torch.no_grad():
        single = net(ours_input[None], outputs=("global",)).global_descriptor[0]
        multi = net(ours_input[None], outputs=("global",), scales=MULTISCALE).global_descriptor[0]
    regions = regional_descriptor(a.hypercolumn[None])[0]
    torch.testing.assert_close(a.global_descriptor, regions, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(b.global_descriptor, multi, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(single, multi, atol=1e-4)


def test_reference_changes_nothing_of_the_lm_given_the_same_inputs_and_pad(tiny_checkpoint):
    ours = Localizer.from_checkpoint(tiny_checkpoint, pad=2, lm_iters=100)
    reference = Localizer.from_checkpoint(tiny_checkpoint, preset="reference")
    for a, b in zip(ours.optimizers, reference.optimizers):
        assert (a.pad, a.num_iters, type(a.dampingnet)) == (b.pad, b.num_iters, type(b.dampingnet))
        assert a.state_dict().keys() == b.state_dict().keys()
        assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    problem, levels = make_levels(
        batch=2, num_points=128, channels=(8, 8, 8), strides=(1, 4, 16), height=96, width=128
    )
    start = perturb(problem.q_from_world, 3.0, 0.1, seed=1)
    with torch.no_grad():
        a = coarse_to_fine(ours.optimizers, levels, start)[-1]
        b = coarse_to_fine(reference.optimizers, levels, start)[-1]
    assert torch.equal(a.pose.R, b.pose.R) and torch.equal(a.pose.t, b.pose.t)
    assert torch.equal(a.status, b.status)
    moved = (start.inv() @ a.pose).magnitude()[1]
    assert (moved > 1e-3).all()  # a real run, not two copies of the start


def test_reference_point_set_keeps_hypercolumn_points_and_masks_them_for_the_lm(two_presets):
    ours, reference, model, images = two_presets
    _, image, camera = query_image(model, images, 2)
    more = 0
    for index in range(len(model.image_names)):
        a, b = ours.database.keyframe(index), reference.database.keyframe(index)
        mask = b.lm_valid if b.lm_valid is not None else torch.ones(len(b.p3d), dtype=torch.bool)
        assert a.lm_valid is None
        # ours = the reference's valid at every level; ours by point index, the reference's in
        # the order of the image's 2D points
        keep = mask.nonzero().squeeze(1)
        keep = keep[torch.argsort(b.point_index[keep])]
        observed = reference.database.observed_in_keypoint_order(index)
        assert observed.tolist() == model.observed_points(index, 3, "keypoints").tolist()
        assert torch.equal(observed[torch.isin(observed, b.point_index)], b.point_index)
        assert torch.equal(b.p3d[keep], a.p3d)
        torch.testing.assert_close(b.hypercolumn[keep], a.hypercolumn)
        for x, y in zip(b.features, a.features):
            torch.testing.assert_close(x[keep], y)
        more += len(b.p3d) - len(a.p3d)
    assert more > 0
    with pytest.raises(ValueError, match="needs the COLMAP model"):
        MapDatabase(reference.database.path).observed_in_keypoint_order(0)
    # the LM uses only the masked points: the same refinement as from our keyframes (the
    # reference's points put in our order: the float32 sums depend on it)
    tensor, camera = ours._prepare_image(image, camera)
    maps = ours._network(tensor[None])[0]
    start = ours.database.poses[2]
    runs = [
        refine_pose(loc.optimizers, [order(loc.database.keyframe(i)) for i in (1, 2)],
                    maps.features, maps.confidences, camera, start)
        for loc in (ours, reference)
    ]  # fmt: skip
    assert runs[0].num_points == runs[1].num_points
    assert torch.equal(runs[0].pose.matrix(), runs[1].pose.matrix())


def order(keyframe: Keyframe) -> Keyframe:
    """``keyframe`` with its points by increasing point index."""
    index = torch.argsort(keyframe.point_index)
    lm_valid = None if keyframe.lm_valid is None else keyframe.lm_valid[index]
    return Keyframe(
        keyframe.p3d[index], keyframe.hypercolumn[index],
        tuple(f[index] for f in keyframe.features), tuple(c[index] for c in keyframe.confidences),
        lm_valid, keyframe.point_index[index],
    )  # fmt: skip


@pytest.fixture
def stub_reference(tmp_path, small_map, stub_model):
    """The reference preset with the stub network, whose zero-mean filters give hypercolumns
    that raw cosines match (a random DRAN's post-ReLU ones match nothing on raw cosines)."""
    sfm, images, model = small_map
    loc = Localizer(
        stub_model, preset_options("reference", num_candidates=3, lm_iters=10), "cpu", None,
        preset_database_options("reference"),
    )  # fmt: skip
    loc.load_map(sfm, images, tmp_path / "reference.h5", progress=False)
    return loc, model, images


def test_reference_matches_at_4a_plus_2_on_raw_cosines(stub_reference):
    reference, model, images = stub_reference
    _, image, camera = query_image(model, images, 0)
    tensor, camera = reference._prepare_image(image, camera)
    hypercolumn = reference._network(tensor[None])[0].hypercolumn
    options = reference.options
    ((p2d, p3d),) = candidate_matches(reference.database, [0], hypercolumn, camera, options)
    ((p2d_center, p3d_center),) = candidate_matches(
        reference.database, [0], hypercolumn, camera,
        dataclasses.replace(options, match_pixel="center"),
    )  # fmt: skip
    assert torch.equal(p3d, p3d_center) and len(p3d) > 100
    torch.testing.assert_close(p2d, p2d_center + 0.5)  # 320x240: divisible by 4
    h, w = hypercolumn.shape[-2:]
    cells = (p2d_center[:, 1] - 1.5) / 4 * w + (p2d_center[:, 0] - 1.5) / 4
    expected = match_pixels(cells.round().long(), (h, w), (240, 320), "reference")
    torch.testing.assert_close(p2d, expected)


def test_reference_pnp_is_opencv_with_its_gates(stub_reference, monkeypatch):
    reference, model, images = stub_reference
    calls = []
    real = pnp_module.PNP_BACKENDS["opencv"]

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setitem(pnp_module.PNP_BACKENDS, "opencv", spy)
    name, image, camera = query_image(model, images, 3)
    result = reference.localize(image, camera, name)
    assert len(calls) == 3  # one per candidate
    expected = {"max_error": 12.0, "min_matches": 13, "min_inliers": 5, "min_inlier_ratio": 0.0}
    assert all(call == expected for call in calls)
    assert result.status == "refined" and result.keyframe == name and result.num_inliers > 100
    # every hypercolumn-valid point is matched, the LM refines those valid at every level
    assert result.num_matches == len(reference.database.keyframe(3).p3d)
    assert result.refinement.num_points < result.num_matches


def test_whitening_pca_and_file_whiten_database_and_queries(two_presets, tmp_path):
    ours, reference, model, images = two_presets
    descriptors = reference.database.global_descriptors
    weight, bias = fit_pca_whitening(descriptors)
    torch.testing.assert_close(
        reference.retrieval_index.descriptors, apply_whitening(descriptors, weight, bias)
    )
    lw = write_whitening_file(tmp_path / "lw.pth", *fit_pca_lw(descriptors))
    from_file = reference.with_options(whitening="file", whitening_file=str(lw))
    torch.testing.assert_close(
        from_file.retrieval_index.descriptors, reference.retrieval_index.descriptors
    )
    # "auto": no whitening below AUTO_PCA_KEYFRAMES keyframes
    assert torch.equal(ours.retrieval_index.descriptors, ours.database.global_descriptors)
    name, image, camera = query_image(model, images, 1)
    for loc in (reference, from_file):
        result = loc.localize(image, camera, name)
        assert result.retrieved[0] == name
    d = descriptors.shape[1]
    write_whitening_file(tmp_path / "small.pth", np.zeros((d - 1, 1)), np.eye(d - 1))
    with pytest.raises(ValueError, match=rf"small\.pth: the whitening takes {d - 1}-dimensional"):
        reference.with_options(whitening="file", whitening_file=str(tmp_path / "small.pth"))
    with pytest.raises(FileNotFoundError, match=r"missing\.pth"):
        reference.with_options(whitening="file", whitening_file=str(tmp_path / "missing.pth"))


def test_reference_resize_reaches_keyframes_and_queries(tmp_path, small_map, stub_model):
    sfm, images, model = small_map
    loc = Localizer(
        stub_model, LocalizerOptions(ratio_factor=0.12, num_candidates=2, lm_iters=10),
        database_options={"resize": "reference", "resize_max": 300},
    )  # fmt: skip
    loc.load_map(sfm, images, tmp_path / "db.h5", progress=False)
    assert (loc.database.options.resize, loc.database.options.resize_max) == ("reference", 300)
    name, image, camera = query_image(model, images, 1)
    tensor, scaled = loc._prepare_image(image, camera)
    expected, expected_camera = prepare_image(image, camera, 300, "reference")
    assert tensor.shape == (3, 225, 300) and torch.equal(tensor, expected)  # not cropped to 16
    torch.testing.assert_close(scaled.data, expected_camera.data)
    assert loc.with_options(mode="R+P").localize(image, camera, name).keyframe == name
    with pytest.raises(ValueError, match="pad 3 needs another database"):
        loc.with_options(pad=3)
