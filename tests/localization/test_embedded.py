"""The pipeline with the embedded default weights on a tiny exported procedural scene."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from dran_lightning.geometry import Pose
from dran_lightning.io.checkpoint import DEFAULT_CHECKPOINT
from dran_lightning.io.images import read_image
from dran_lightning.io.lists import QueryEntry, read_poses, read_query_list
from dran_lightning.localization import Localizer, refine_pose
from dran_lightning.localization.features import prepare_image
from dran_lightning.localization.rerank import candidate_matches

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no embedded weights")


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    from dran_lightning.world import export_scene

    root = tmp_path_factory.mktemp("embedded")
    bench = export_scene(root / "b", seed=0, num_db=6, queries_per_condition=1,
                             image_size=(320, 240))  # fmt: skip
    loc = Localizer.from_checkpoint(None, num_candidates=3)  # the options the weights record
    loc.load_map(bench.sfm, bench.images, root / "db.h5", progress=False)
    return bench, loc


def test_embedded_weights_pose_per_query_and_refinement(embedded):
    bench, loc = embedded
    entries = read_query_list(bench.queries)
    results = loc.localize_list(entries, bench.images)
    assert [r.name for r in results] == [e.name for e in entries]
    assert all(r.q_from_world is not None and r.status != "failed" for r in results)
    for r in results:  # the covariance of the returned pose, from the LM or the PnP
        if r.status in ("refined", "pnp_only"):
            assert r.covariance.shape == (6, 6) and np.allclose(r.covariance, r.covariance.T)
            assert np.linalg.eigvalsh(r.covariance).min() > 0, r.name
        assert r.reliable == (r.reliability == "")

    # from a perturbed ground-truth pose, the refinement against the keyframe that sees most of
    # the query's points cuts the error
    gt = read_poses(bench.gt_poses)
    entry = entries[0]
    T = Pose.from_colmap(*(torch.from_numpy(x) for x in gt[entry.name]))
    image, camera = prepare_image(read_image(bench.images / entry.name), entry.camera())
    with torch.no_grad():
        out = loc.model.extractor(image[None])
    keyframes = [loc.database.keyframe(i) for i in range(len(loc.database))]
    visible = [int(camera.project(T.transform(kf.p3d))[1].sum()) for kf in keyframes]
    keyframe = keyframes[max(range(len(visible)), key=visible.__getitem__)]  # best overlap
    before, after = [], []
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        delta = torch.cat([0.3 * torch.randn(3, generator=g), 0.03 * torch.randn(3, generator=g)])
        init = T.retract(delta.double())
        refinement = refine_pose(loc.optimizers, [keyframe], [f[0] for f in out.features],
                                 [c[0] for c in out.confidences], camera, init)  # fmt: skip
        pose = refinement.pose
        assert pose is not None, refinement.message
        before.append(float((init.inv() @ T).magnitude()[1]))
        after.append(float((pose.inv() @ T).magnitude()[1]))
    assert sum(after) < 0.6 * sum(before), (before, after)


@pytest.mark.parametrize("mode", ["full", "R+A"])
def test_junk_queries_are_never_refined(embedded, mode):
    bench, loc = embedded
    loc = loc.with_options(mode=mode)
    entry = read_query_list(bench.queries)[0]
    image = read_image(bench.images / entry.name)
    rng = np.random.default_rng(0)
    for blank in (np.zeros_like(image), np.ones_like(image), np.full_like(image, 0.5)):
        with pytest.raises(ValueError, match="the image is blank"):
            loc.localize(blank, entry.camera(), entry.name)
    junk = {
        "noise": rng.random(image.shape).astype(np.float32),
        "mirrored": np.ascontiguousarray(image[:, ::-1]),
        "upside down": np.ascontiguousarray(image[::-1]),
    }
    for what, picture in junk.items():
        result = loc.localize(picture, entry.camera(), entry.name)
        assert result.status != "refined", (what, result.message)
        assert not result.reliable and result.reliability, what
        if result.refinement is not None and result.refinement.pose is not None:
            assert "refinement rejected" in result.message, what
        if result.status == "pnp_only" and result.refinement is not None:
            assert result.confidence.unconfirmed, what  # the dense features disagreed
    real = loc.localize(image, entry.camera(), entry.name)
    assert real.confidence.unconfirmed == (real.status == "pnp_only")
    params = list(entry.params)
    params[:2] = [1e9, 1e9]  # a focal length that puts the camera absurdly far away
    far = QueryEntry(entry.name, entry.model, entry.width, entry.height, tuple(params))
    assert loc.localize(image, far.camera(), entry.name).status != "refined"


def test_our_ratio_test_filters_where_the_reference_factor_accepts_everything(embedded):
    """With centred hypercolumns the reference's k = 0.12 h w accepts every point; our default
    k = 0.003 h w rejects most of the wrong ones and keeps enough for PnP (the test above)."""
    bench, loc = embedded
    db, keyframes = loc.database, list(range(len(loc.database)))
    points = sum(len(db.keyframe(i).p3d) for i in keyframes)
    for entry in read_query_list(bench.queries):
        image, camera = loc._prepare_image(read_image(bench.images / entry.name), entry.camera())
        hypercolumn = loc._network(image[None])[0].hypercolumn
        accepted = {}
        for factor in (loc.options.ratio_factor, 0.12):
            options = replace(loc.options, ratio_factor=factor, unique_cells=False)
            matches = candidate_matches(db, keyframes, hypercolumn, camera, options)
            accepted[factor] = sum(len(p2d) for p2d, _ in matches) / points
        assert loc.options.ratio_factor == 0.003
        assert accepted[0.12] > 0.99 and 0.1 < accepted[0.003] < 0.6, (entry.name, accepted)


def test_localize_modes_equals_separate_runs_with_one_network_pass(embedded, monkeypatch):
    """``localize_modes`` gives each mode the results of its own run, from one forward pass per
    query and one re-ranking for full and R+P; a missing image fails in every mode."""
    import dran_lightning.localization.localizer as localizer_module

    bench, loc = embedded
    entries = read_query_list(bench.queries)
    missing = replace(entries[0], name="query/missing.png")
    modes = ("full", "R+A", "R+P")
    separate = {m: loc.with_options(mode=m).localize_list(entries, bench.images) for m in modes}
    passes, reranks = [], []
    network, rerank = Localizer._network, localizer_module.rerank_candidates
    monkeypatch.setattr(
        Localizer, "_network", lambda self, x: passes.append(len(x)) or network(self, x)
    )
    monkeypatch.setattr(localizer_module, "rerank_candidates",
                        lambda *a, **k: reranks.append(1) or rerank(*a, **k))  # fmt: skip
    together = loc.localize_modes([*entries, missing], bench.images, modes, details=("full",))
    assert sum(passes) == len(entries) and len(reranks) == len(entries)
    for mode in modes:
        assert [r.name for r in together[mode]] == [e.name for e in entries] + [missing.name]
        assert together[mode][-1].status == "failed"
        assert all((r.details is not None) == (mode == "full") for r in together[mode][:-1])
        for one, other in zip(separate[mode], together[mode]):
            assert (one.status, one.reliable, one.num_inliers) == (
                other.status,
                other.reliable,
                other.num_inliers,
            ), mode
            torch.testing.assert_close(one.q_from_world.t, other.q_from_world.t, atol=1e-6, rtol=0)
            torch.testing.assert_close(one.q_from_world.R, other.q_from_world.R, atol=1e-6, rtol=0)
