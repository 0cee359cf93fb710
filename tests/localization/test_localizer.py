import numpy as np
import pytest
import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.io.images import read_image
from dran_lightning.io.lists import QueryEntry
from dran_lightning.localization import Localizer, LocalizerOptions, refine_pose
from dran_lightning.localization.features import prepare_image

#: TextureNet's hypercolumns are smooth (neighbouring cells nearly equal), so our default rank
#: factor 0.003 (k = 14 of its 80x60 cells, all within about two cells of the best) rejects
#: most points; these tests are about the pipeline and take the reference's factor.
STUB = {"ratio_factor": 0.12}


def gt_pose(model, i):
    return Pose(
        torch.from_numpy(model.R_cam_from_world[i]), torch.from_numpy(model.t_cam_from_world[i])
    )


def camera(model, i):
    return Camera(torch.from_numpy(model.cameras[i]), model.camera_models[i])


def errors(pose, gt):
    dR, dt = (pose.inv() @ gt).magnitude()
    return float(dR), float(dt)


@pytest.fixture
def localizer(tmp_path, small_map, stub_model):
    sfm, images, _ = small_map
    loc = Localizer(stub_model, LocalizerOptions(num_candidates=3, lm_iters=20, **STUB))
    loc.load_map(sfm, images, tmp_path / "db.h5", progress=False)
    return loc


def test_keyframe_queries_all_modes(localizer, small_map):
    _, images, model = small_map
    for mode in ("full", "R+P", "R+A"):
        loc = localizer.with_options(mode=mode)
        for i in (0, 3):
            name = model.image_names[i]
            res = loc.localize(read_image(images / name), camera(model, i), name)
            assert res.keyframe == name and res.retrieved[0] == name
            dR, dt = errors(res.q_from_world, gt_pose(model, i))
            if mode == "R+P":
                assert res.status == "pnp_only" and res.num_inliers > 100
                assert dR < 0.5 and dt < 0.05
            elif mode == "R+A":  # starts at the exact keyframe pose; must stay there
                assert res.status == "refined" and res.num_inliers == 0
                assert dR < 0.2 and dt < 0.02
            else:
                assert res.status == "refined" and res.num_inliers > 100
                assert dR < 0.3 and dt < 0.03
            # the covariance of the returned pose: the LM's when refined, else the PnP's
            if mode == "full":
                assert res.covariance is res.refinement.covariance
            assert res.covariance.shape == (6, 6)
            assert res.confidence.num_inliers == res.num_inliers
            # a keyframe's own image: reliable from the PnP; R+A has no PnP to support it
            assert res.reliable == (mode != "R+A"), res.reliability
            assert set(res.timings) == {
                "image",
                "network",
                "retrieval",
                "matching",
                "pnp",
                "refinement",
                "total",
            }


def test_screened_matching_gives_the_float32_poses(localizer, small_map, tmp_path):
    sfm, images, model = small_map
    # the exact storage: int8 codes make points' descriptors tie exactly, and a score's
    # rounding (the screens' summation order) then picks another of them per query cell
    localizer.load_map(sfm, images, tmp_path / "exact.h5", progress=False, storage="exact")
    exact = localizer.with_options(match_screen="none")
    for i in (1, 2):
        name, cam = model.image_names[i], camera(model, i)
        screened = localizer.localize(read_image(images / name), cam, name)
        plain = exact.localize(read_image(images / name), cam, name)
        assert screened.status == plain.status == "refined"
        assert screened.num_matches == plain.num_matches > 100
        assert screened.num_inliers == plain.num_inliers
        dR, dt = errors(screened.q_from_world, plain.q_from_world)
        assert dR < 1e-4 and dt < 1e-5


def test_refinement_reduces_error_from_perturbed_pose(localizer, small_map):
    _, images, model = small_map
    db = localizer.database
    i = 1
    image, cam = prepare_image(read_image(images / model.image_names[i]), camera(model, i))
    out = localizer.model.extractor(image[None])
    gt = gt_pose(model, i)
    g = torch.Generator().manual_seed(0)
    before, after = [], []
    for _ in range(5):
        delta = torch.cat([0.15 * torch.randn(3, generator=g), 0.03 * torch.randn(3, generator=g)])
        init = gt.retract(delta.double())
        refinement = refine_pose(
            localizer.optimizers,
            [db.keyframe(i)],
            [f[0] for f in out.features],
            [c[0] for c in out.confidences],
            cam,
            init,
        )
        pose = refinement.pose
        assert pose is not None, refinement.message
        before.append(errors(init, gt))
        after.append(errors(pose, gt))
    before, after = np.array(before), np.array(after)
    assert np.all(after[:, 1] < 0.25 * before[:, 1])  # translation error cut by 4x at least
    assert np.median(after[:, 0]) < 0.25 * np.median(before[:, 0])


def test_fallback_without_pnp_and_bad_queries(tmp_path, localizer, small_map):
    _, images, model = small_map
    strict = localizer.with_options(pnp_min_matches=10_000)  # PnP never runs
    name = model.image_names[2]
    res = strict.localize(read_image(images / name), camera(model, 2), name)
    # no PnP success: refined from the top-1 keyframe's pose with its observations alone
    assert res.status == "refined" and res.num_inliers == 0
    assert res.message == "no candidate passed PnP"
    assert errors(res.q_from_world, gt_pose(model, 2))[1] < 0.03
    db = localizer.database
    top = db.keyframe(db.names.index(res.retrieved[0]))
    usable = len(top.p3d) if top.lm_valid is None else int(top.lm_valid.sum())
    assert res.refinement.num_points == usable
    # the reference's fallback: every candidate's observations, the same start
    every = strict.with_options(fallback_candidates=None)
    ref = every.localize(read_image(images / name), camera(model, 2), name)
    assert ref.status == "refined" and ref.message == "no candidate passed PnP"
    assert ref.refinement.num_points > 2 * res.refinement.num_points
    assert errors(ref.q_from_world, gt_pose(model, 2))[1] < 0.03
    rp = strict.with_options(mode="R+P").localize(read_image(images / name), camera(model, 2))
    assert rp.status == "retrieval_only" and "no candidate passed PnP" in rp.message
    torch.testing.assert_close(rp.q_from_world.t, gt_pose(model, 2).t)  # the top-1 pose

    (images / "query").mkdir()
    (images / "query" / "corrupt.png").write_bytes(b"\x89PNG broken")
    cam = list(model.cameras[0])
    params = (cam[2], cam[3], cam[4] + 0.5, cam[5] + 0.5)
    entries = [
        QueryEntry("query/missing.png", "PINHOLE", 320, 240, params),
        QueryEntry(name, "PINHOLE", 320, 240, params),
        QueryEntry("query/corrupt.png", "PINHOLE", 320, 240, params),
        QueryEntry(model.image_names[0], "PINHOLE", 640, 480, params),  # wrong size
    ]
    results = localizer.localize_list(entries, images, batch_size=2)
    assert [r.name for r in results] == [e.name for e in entries]
    assert [r.status for r in results] == ["failed", "refined", "failed", "failed"]
    assert "not found" in results[0].message and results[0].q_from_world is None
    assert "cannot decode" in results[2].message
    assert "camera says 640x480" in results[3].message


def test_the_shortlist_is_re_ranked_except_in_mode_r_a(localizer):
    # R+A starts from its first candidate's pose: the descriptor's first keyframe
    assert localizer.retrieval_index.shortlist is not None
    assert localizer.with_options(mode="R+P").retrieval_index.shortlist is not None
    assert localizer.with_options(mode="R+A").retrieval_index.shortlist is None
    assert localizer.with_options(retrieval_shortlist=3).retrieval_index.shortlist is None


def test_lm_options_apply_to_own_optimizer_copies(stub_model):
    from dran_lightning.optim import FixedDamping, LearnedDamping

    loc = Localizer(stub_model, LocalizerOptions(lm_iters=7, lm_damping=0.05))
    assert all(isinstance(o.dampingnet, FixedDamping) for o in loc.optimizers)
    assert all(float(o.dampingnet().max()) == pytest.approx(0.05) for o in loc.optimizers)
    assert all(o.num_iters == 7 for o in loc.optimizers)
    # the model's own optimizers are untouched
    assert all(isinstance(o.dampingnet, LearnedDamping) for o in stub_model.optimizer)
    assert all(o.num_iters == 15 for o in stub_model.optimizer)


def test_options_validation(localizer, small_map):
    with pytest.raises(ValueError, match="mode must be one of"):
        LocalizerOptions(mode="R+X")
    with pytest.raises(ValueError, match="needs another database"):
        localizer.with_options(mode="light")
    with pytest.raises(ValueError, match="num_candidates must be >= 1"):
        LocalizerOptions(num_candidates=0)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        Localizer.from_checkpoint("/nonexistent.ckpt")


def test_light_mode_and_bfloat16(tmp_path, small_map, stub_model):
    sfm, images, model = small_map
    light = Localizer(
        stub_model, LocalizerOptions(mode="light", num_candidates=2, lm_iters=10, **STUB)
    )
    db = light.load_map(sfm, images, tmp_path / "light.h5", progress=False)
    assert db.options.hypercolumn == "light"
    assert db.keyframe(0).hypercolumn.shape[1] == 12  # TextureNet's light half
    name = model.image_names[1]
    res = light.localize(read_image(images / name), camera(model, 1), name)
    assert res.status == "refined" and errors(res.q_from_world, gt_pose(model, 1))[1] < 0.05
    subset = light.light_subset(2000)
    assert len(subset) == 512 and len(set(subset.tolist())) == 512
    np.testing.assert_array_equal(subset, light.light_subset(2000))  # fixed seed
    np.testing.assert_array_equal(light.light_subset(100), np.arange(100))

    bf16 = Localizer(stub_model, LocalizerOptions(compute_dtype="bfloat16", lm_iters=10, **STUB))
    bf16.load_map(sfm, images, tmp_path / "bf16.h5", progress=False)
    res = bf16.localize(read_image(images / name), camera(model, 1), name)
    assert res.status == "refined" and errors(res.q_from_world, gt_pose(model, 1))[1] < 0.05


@pytest.mark.parametrize(
    ("model_name", "params"),
    [("SIMPLE_RADIAL", (200.0, 160.0, 120.0, -0.08)),
     ("OPENCV", (200.0, 205.0, 160.0, 120.0, -0.05, 0.01, 0.001, -0.001))],
)  # fmt: skip
def test_distorted_camera_models(tmp_path, stub_model, model_name, params):
    from dran_lightning.io.colmap import read_model
    from tests.localization.helpers import make_reconstruction, write_images

    sfm, _, _ = make_reconstruction(tmp_path, 3, 250, model=model_name, params=params)
    sfm_model = read_model(sfm)
    write_images(tmp_path / "images", list(sfm_model.image_names), (320, 240))
    loc = Localizer(stub_model, LocalizerOptions(num_candidates=2, lm_iters=10, **STUB))
    loc.load_map(sfm, tmp_path / "images", progress=False)
    name = sfm_model.image_names[2]
    res = loc.localize(read_image(tmp_path / "images" / name), camera(sfm_model, 2), name)
    assert res.status == "refined" and res.num_inliers > 100
    dR, dt = errors(res.q_from_world, gt_pose(sfm_model, 2))
    assert dR < 0.3 and dt < 0.03


def test_localize_before_load_map_names_the_missing_step(stub_model):
    loc = Localizer(stub_model)
    camera = Camera.from_model("PINHOLE", 64, 48, [50.0, 50.0, 32.0, 24.0])
    with pytest.raises(RuntimeError, match="no map loaded"):
        loc.localize(np.zeros((48, 64, 3), np.float32), camera)
    with pytest.raises(RuntimeError, match="no map loaded"):
        loc.localize_list([QueryEntry("q.png", "PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))], ".")


def test_statuses_are_strings_and_summaries_count_them():
    from dran_lightning.localization import QueryResult, QueryStatus, summarize

    results = [
        QueryResult("a", "refined", Pose.identity(), reliable=True),
        QueryResult("b", QueryStatus.PNP_ONLY, Pose.identity()),
        QueryResult.failure("c", "unreadable"),
    ]
    assert results[0].status is QueryStatus.REFINED and results[0].status == "refined"
    assert f"{results[1].status}" == "pnp_only" and results[1].to_record()["status"] == "pnp_only"
    with pytest.raises(ValueError):
        QueryResult("d", "converged", None)
    expected = (
        "localized 2 / 3 queries (refined 1, pnp_only 1, retrieval_only 0, prior_only 0, "
        "failed 1), reliable 1\n"
        "  failed c: unreadable"
    )
    assert summarize(results) == expected
    assert summarize([r.to_record() for r in results]) == expected


def test_given_candidates_replace_the_retrieval(localizer, small_map):
    _, images, model = small_map
    name, other = model.image_names[1], model.image_names[3]
    given = [other, name]  # not the retrieval's order
    res = localizer.localize(read_image(images / name), camera(model, 1), name, candidates=given)
    assert res.retrieved == tuple(given) and res.keyframe == name  # most inliers wins
    assert res.status == "refined" and res.num_inliers > 100
    dR, dt = errors(res.q_from_world, gt_pose(model, 1))
    assert dR < 0.5 and dt < 0.05
    with pytest.raises(ValueError, match=r"not in the map: db/999\.png"):
        localizer.localize(read_image(images / name), camera(model, 1), candidates=["db/999.png"])
    entries = [
        QueryEntry(n, "PINHOLE", 320, 240, (200.0, 200.0, 160.0, 120.0))
        for n in model.image_names[:2]
    ]
    results = localizer.localize_list(entries, images, candidates={entries[0].name: [other]})
    assert results[0].retrieved == (other,)
    assert results[1].status == "failed" and "no candidate keyframes" in results[1].message


def test_prior_poses_pick_the_candidates_instead_of_the_retrieval(localizer, small_map):
    _, images, model = small_map
    name, gt = model.image_names[2], gt_pose(model, 2)
    prior = gt.retract(torch.tensor([0.3, -0.2, 0.3, 0.05, -0.08, 0.06], dtype=torch.float64))
    res = localizer.localize(read_image(images / name), camera(model, 2), name, prior=prior)
    assert res.status == "refined" and res.retrieved == ()
    picked = [c for c, _ in res.candidates]  # the two keyframes nearest to the prior
    assert len(picked) == 2 and "db/002.png" in picked
    assert res.num_inliers > 100  # the start is the PnP pose of those keyframes
    assert errors(res.q_from_world, gt)[1] < 0.1 * errors(prior, gt)[1]
    # without a PnP pose the prior itself is refined, and checked against the same matches
    no_pnp = localizer.with_options(pnp_min_matches=10_000)
    res = no_pnp.localize(read_image(images / name), camera(model, 2), name, prior=prior)
    assert torch.allclose(res.q_from_world_init.matrix(), prior.matrix())
    assert res.status in ("refined", "prior_only")
    if res.status == "refined":
        assert errors(res.q_from_world, gt)[1] < errors(prior, gt)[1]
    else:
        assert "refinement rejected" in res.message
    # from a pose looking away from the whole map: nothing to refine against
    away = Pose.from_aa(torch.tensor([0.0, np.pi, 0.0]).double(), torch.zeros(3).double()) @ gt
    res = localizer.localize(read_image(images / name), camera(model, 2), name, prior=away)
    assert res.status == "prior_only" and "looking the same way" in res.message
    assert torch.allclose(res.q_from_world.matrix(), away.matrix())
    entry = QueryEntry(name, "PINHOLE", 320, 240, (200.0, 200.0, 160.0, 120.0))
    (missing,) = localizer.localize_list([entry], images, priors={})
    assert missing.status == "failed" and "no prior pose" in missing.message


def test_retrieval_filter_restricts_the_keyframes(localizer, small_map):
    _, images, model = small_map
    name = model.image_names[0]
    only = localizer.with_options(retrieval_filter=r"00[23]\.png$", num_candidates=2)
    res = only.localize(read_image(images / name), camera(model, 0), name)
    assert set(res.retrieved) <= {"db/002.png", "db/003.png"} and len(res.retrieved) == 2
    with pytest.raises(ValueError, match="matches no keyframe"):
        localizer.with_options(retrieval_filter="^query/")
    with pytest.raises(ValueError, match="retrieval_filter"):
        LocalizerOptions(retrieval_filter="(")
