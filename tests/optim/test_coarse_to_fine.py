import pytest
import torch

from dran_lightning.optim import FeatureMetricLM, LMStatus, coarse_to_fine
from tests.optim.problems import make_levels, perturb, reprojection_error


def three_levels(batch=8, seed=0):
    return make_levels(
        batch, 64, (8, 8, 8), (1, 2, 4), height=96, width=128, min_wavelength=8, seed=seed
    )


def test_coarse_to_fine_widens_the_basin():
    problem, levels = three_levels(seed=1)
    T_init = perturb(problem.q_from_world, 10, 0.5, seed=2)
    optimizers = torch.nn.ModuleList(FeatureMetricLM(num_iters=20, pad=1) for _ in range(3)).eval()
    with torch.no_grad():
        results = coarse_to_fine(optimizers, levels, T_init)
        fine_only = optimizers[0](*_args(levels[0]), T_init)
    assert len(results) == 3
    assert levels[2].F_q.shape[-2:] == (24, 32) and levels[2].camera.size[0].tolist() == [32, 24]
    errors = [reprojection_error(problem, r.pose) for r in results]
    assert (errors[-1] < 0.5).float().mean() >= 0.85
    assert (errors[-1] < 0.5).float().mean() > (
        reprojection_error(problem, fine_only.pose) < 0.5
    ).float().mean()
    assert not any(r.failed.any() for r in results)
    assert (results[-1].status == LMStatus.CONVERGED).float().mean() >= 0.8


def _args(level):
    return level.p3d, level.F_ref, level.W_ref, level.F_q, level.C_q, level.camera


def test_detached_between_levels_in_training():
    problem, levels = three_levels(batch=2, seed=3)
    F_q_coarse = levels[2].F_q.clone().requires_grad_()
    levels[2] = type(levels[2])(*_args(levels[2])[:3], F_q_coarse, *_args(levels[2])[4:])
    T_init = perturb(problem.q_from_world, 3, 0.2, seed=4)
    optimizers = torch.nn.ModuleList(FeatureMetricLM(num_iters=2, pad=1) for _ in range(3))
    fine = coarse_to_fine(optimizers.train(), levels, T_init)[-1]
    (grad,) = torch.autograd.grad(fine.pose.t.sum(), F_q_coarse, allow_unused=True)
    assert grad is None  # cut off between levels
    fine = coarse_to_fine(optimizers.train(), levels, T_init, detach_between=False)[-1]
    (grad,) = torch.autograd.grad(fine.pose.t.sum(), F_q_coarse)
    assert grad.abs().sum() > 0


def test_levels_to_run_and_bad_levels():
    problem, levels = three_levels(batch=2, seed=5)
    optimizers = torch.nn.ModuleList(FeatureMetricLM(num_iters=2, pad=1) for _ in range(3))
    results = coarse_to_fine(optimizers, [levels[0], levels[1], None], problem.q_from_world, (1, 0))
    assert len(results) == 2
    with pytest.raises(ValueError, match="level 2 has no optimizer or no inputs"):
        coarse_to_fine(optimizers, [levels[0], levels[1], None], problem.q_from_world)
    with pytest.raises(ValueError, match="at least one level"):
        coarse_to_fine(optimizers, levels, problem.q_from_world, ())
