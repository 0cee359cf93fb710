"""The typed values between the localizer's stages: the prior of a listed query, the mode's
plan, the candidates of a prior pose, and the verdict on the stages' outcomes."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.localization import MODES, Localizer, LocalizerOptions, QueryStatus, Refinement
from dran_lightning.localization.map_geometry import MIN_PRIOR_POINTS, MapGeometry
from dran_lightning.localization.rerank import Reranking
from dran_lightning.localization.stages import (
    NO_RETRIEVAL,
    Evidence,
    ModePlan,
    PreparedQuery,
    QueryMaps,
    Retrieval,
    listed_prior,
)
from dran_lightning.localization.verdict import Outcome, StageSeconds, timings, verdict
from dran_lightning.optim import LMStatus


def _camera() -> Camera:
    """A 64x48 pinhole camera, focal length 50."""
    return Camera(
        torch.tensor([64.0, 48.0, 50.0, 50.0, 31.5, 23.5, 0, 0, 0, 0], dtype=torch.float64)
    )


def _pose(z: float = 0.0) -> Pose:
    """A world-to-camera pose looking along world z from (0, 0, z)."""
    eye = torch.eye(3, dtype=torch.float64)
    return Pose(eye, torch.tensor([0.0, 0.0, -z], dtype=torch.float64))


def test_a_list_without_priors_is_no_prior_and_a_query_it_leaves_out_fails():
    prior = _pose(1.0)
    assert listed_prior(None, "q") is None
    assert listed_prior({"q": prior}, "q") is prior
    assert listed_prior({"q": None}, "q") is None  # given as "none for this query"
    with pytest.raises(ValueError, match="no prior pose given for this query"):
        listed_prior({"other": prior}, "q")


def test_every_mode_has_its_plan(stub_model):
    plans = {mode: ModePlan.of(mode) for mode in MODES}
    flags = {m: (p.reranks, p.refines, p.light) for m, p in plans.items()}
    assert flags == {
        "full": (True, True, False),
        "R+A": (False, True, False),
        "R+P": (True, False, False),
        "light": (True, True, True),
    }
    assert all(plan.mode == mode for mode, plan in plans.items())
    localizer = Localizer(stub_model, LocalizerOptions(mode="R+P"))
    assert localizer.plan is plans["R+P"]
    assert localizer.with_options(mode="R+A").plan is plans["R+A"]


def _map(centres: list[float], points: torch.Tensor) -> tuple[MapGeometry, SimpleNamespace]:
    """Keyframes at ``(0, 0, z)`` for z in ``centres``, all looking along +z, each with the
    world ``points (N, 3)``."""
    z = torch.tensor(centres, dtype=torch.float64)
    geometry = MapGeometry(
        centres=torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], dim=-1),
        axes=torch.tensor([[0.0, 0.0, 1.0]] * len(centres), dtype=torch.float64),
        extent=10.0,
    )
    return geometry, SimpleNamespace(keyframe_points=lambda i: points)


def test_a_prior_picks_the_nearest_keyframes_that_see_its_points():
    ahead = torch.tensor(
        [[x, y, 5.0] for x in (-1, -0.5, 0, 0.5, 1) for y in (-1, 0, 1)], dtype=torch.float64
    )
    assert len(ahead) >= MIN_PRIOR_POINTS
    geometry, database = _map([0.0, 1.0, 2.0, 9.0], ahead)
    found = geometry.prior_candidates(database, _pose(0.9), _camera(), count=2)
    assert found.keyframes == (1, 0) and found.problem == ""
    # from beyond the points, every keyframe's points are behind the camera: a given prior
    # that finds no candidate, with the reason
    lost = geometry.prior_candidates(database, _pose(6.0), _camera(), count=2)
    assert lost.keyframes == ()
    assert f"sees {MIN_PRIOR_POINTS} map points (at most 0)" in lost.problem


def _outcome(refinement: Refinement | None, **changes) -> Outcome:
    query = PreparedQuery("q", torch.zeros(3, 48, 64), _camera(), seconds=0.5)
    maps = QueryMaps(torch.zeros(4), torch.zeros(4, 12, 16), (), ())
    values = dict(
        query=query, maps=maps, retrieval=NO_RETRIEVAL, start=_pose(0.0),
        status=QueryStatus.RETRIEVAL_ONLY, message="no candidate passed PnP",
        refinement=refinement, evidence=Evidence(), rerank=None, winner=None, keyframe=None,
        seconds=StageSeconds(network=0.125, refinement=4.0), details=False,
    )  # fmt: skip
    return Outcome(**{**values, **changes})


def _refinement(pose: Pose | None, message: str = "") -> Refinement:
    status = LMStatus.CONVERGED if pose is not None else LMStatus.TOO_FEW_POINTS
    return Refinement(pose, message, (0,), (status,), ((1.0, 0.5),), 100, 90, np.eye(6))


def test_the_verdict_keeps_a_refined_pose_only_where_it_passes_its_checks():
    geometry, database = _map([0.0, 1.0], torch.zeros(1, 3))
    database.names = ["a", "b"]
    options = LocalizerOptions()
    inside = verdict(_outcome(_refinement(_pose(0.5))), options, database, geometry)
    assert inside.status == QueryStatus.REFINED
    assert inside.q_from_world.t.tolist() == [0.0, 0.0, -0.5]
    assert inside.message == "no candidate passed PnP"
    assert np.array_equal(inside.covariance, np.eye(6))
    # 50 from the nearest keyframe, the map's extent 10: the start's pose and status stay
    outside = verdict(_outcome(_refinement(_pose(51.0))), options, database, geometry)
    assert outside.status == QueryStatus.RETRIEVAL_ONLY and outside.covariance is None
    assert outside.q_from_world.t.tolist() == [0.0, 0.0, 0.0]
    assert outside.message.startswith("no candidate passed PnP; refinement rejected: the refined")
    failed = verdict(_outcome(_refinement(None, "level 0 failed")), options, database, geometry)
    assert failed.message == "no candidate passed PnP; level 0 failed"
    assert failed.q_from_world_init.t.tolist() == [0.0, 0.0, 0.0]


def test_timings_add_the_stages_seconds():
    retrieval = Retrieval((0,), (0.9,), (0,), seconds=0.25)
    rerank = Reranking((), seconds_matching=1.0, seconds_pnp=2.0)
    seconds = StageSeconds(network=0.125, refinement=4.0, matching=8.0)
    outcome = _outcome(None, retrieval=retrieval, rerank=rerank, seconds=seconds)
    assert timings(outcome) == {
        "image": 0.5, "network": 0.125, "retrieval": 0.25, "matching": 9.0, "pnp": 2.0,
        "refinement": 4.0, "total": 15.875,
    }  # fmt: skip
    assert timings(_outcome(None))["matching"] == 0.0
