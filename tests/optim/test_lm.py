import math

import pytest
import torch

from dran_lightning.geometry import Pose
from dran_lightning.optim import (
    FeatureMetricLM,
    LMLevel,
    LMStatus,
    analytic_jacobian,
    autograd_jacobian,
    normal_equations,
    scaled_cauchy,
)
from tests.optim.problems import make_problem, perturb, reprojection_error


def solve(optimizer, problem, T_init, **kwargs):
    p = problem
    return optimizer(p.p3d, p.F_ref, p.W_ref, p.F_q, p.C_q, p.camera, T_init, **kwargs)


def test_converges_on_200_synthetic_cases():
    problem = make_problem(batch=200, num_points=64, channels=8, seed=1)
    depth = 5.0  # make_problem's scene depth
    T_init = perturb(problem.q_from_world, max_deg=10, max_dist=0.1 * depth, seed=2)
    deg, dist = (T_init @ problem.q_from_world.inv()).magnitude()
    assert deg.max() <= 10 + 1e-4 and deg.mean() > 4 and dist.max() <= 0.5 + 1e-6
    optimizer = FeatureMetricLM(num_iters=40).eval()
    with torch.no_grad():
        result = solve(optimizer, problem, T_init)
    error_init = reprojection_error(problem, T_init)
    error = reprojection_error(problem, result.pose)
    assert error_init.median() > 3  # pixels, in an 80 x 60 image
    assert (error < 0.5).float().mean() >= 0.95
    assert not result.failed.any()
    assert (result.status == LMStatus.CONVERGED).float().mean() >= 0.8
    assert (result.cost[:, -1] <= result.cost[:, 0]).all()
    assert result.num_valid.shape == (200,) and (result.num_valid >= 10).all()


def test_early_stop_only_in_eval_mode_at_multiples_of_10():
    problem = make_problem(batch=4, num_points=64, channels=8, seed=16)
    T_init = perturb(problem.q_from_world, 3, 0.1, seed=17)
    optimizer = FeatureMetricLM(num_iters=40)
    with torch.no_grad():
        evaluated = solve(optimizer.eval(), problem, T_init)
        trained = solve(optimizer.train(), problem, T_init)
    iterations = evaluated.cost.shape[1] - 1
    assert iterations < 40 and iterations % 10 == 1  # stopped right after i = 0, 10, 20, ...
    assert (evaluated.status == LMStatus.CONVERGED).all()
    assert trained.cost.shape == (4, 41)


def test_singular_and_failed_elements_keep_their_pose():
    problem = make_problem(batch=4, num_points=64, channels=4, seed=3)
    T_init = perturb(problem.q_from_world, max_deg=5, max_dist=0.2, seed=4)
    F_q, F_ref, p3d = problem.F_q.clone(), problem.F_ref.clone(), problem.p3d.clone()
    F_q[1] = 0.5  # constant field: no information on the pose -> singular
    behind_camera = torch.tensor([0.0, 0.0, -3.0]).expand(64, 3)  # every point invalid
    p3d[2] = T_init[2].inv().transform(behind_camera)
    F_ref[3, 0, 0] = float("nan")
    optimizer = FeatureMetricLM(num_iters=20).eval()
    p = problem
    result = optimizer(p3d, F_ref, p.W_ref, F_q, p.C_q, p.camera, T_init)
    expected = [LMStatus.CONVERGED, LMStatus.SINGULAR, LMStatus.TOO_FEW_POINTS, LMStatus.NAN]
    assert result.status.tolist() == [int(s) for s in expected]
    assert result.failed.tolist() == [False, True, True, True]
    for b in (1, 2, 3):
        assert torch.equal(result.pose.R[b], T_init.R[b]) and torch.equal(
            result.pose.t[b], T_init.t[b]
        )
    assert reprojection_error(problem, result.pose)[0] < 0.5
    assert torch.isfinite(result.pose.R).all() and torch.isfinite(result.pose.t).all()


def test_mask_invalidates_points():
    problem = make_problem(batch=2, num_points=32, channels=4, seed=5)
    mask = torch.ones(2, 32, dtype=torch.bool)
    mask[1, 5:] = False  # 5 points left < min_valid
    result = solve(FeatureMetricLM(num_iters=3), problem, problem.q_from_world, mask=mask)
    assert result.status.tolist() == [LMStatus.CONVERGED, LMStatus.TOO_FEW_POINTS]  # from the truth
    assert result.num_valid.tolist() == [32, 5]


def test_training_mode_runs_all_iterations_and_is_differentiable():
    problem = make_problem(batch=3, num_points=64, channels=4, seed=6)
    F_q = problem.F_q.clone().requires_grad_()
    C_q = problem.C_q.clone().requires_grad_()
    optimizer = FeatureMetricLM(num_iters=7).train()
    T_init = perturb(problem.q_from_world, 5, 0.3, seed=7)
    p = problem
    result = optimizer(p.p3d, p.F_ref, p.W_ref, F_q, C_q, p.camera, T_init)
    assert result.cost.shape == (3, 8)
    loss = reprojection_error(problem, result.pose).sum()
    loss.backward()
    for grad in (F_q.grad, C_q.grad, optimizer.dampingnet.const.grad):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_gradcheck_through_unrolled_iterations():
    problem = make_problem(
        batch=2, num_points=12, channels=3, height=12, width=16, seed=8, dtype=torch.float64
    )
    T_init = perturb(problem.q_from_world, 3, 0.2, seed=9)
    optimizer = FeatureMetricLM(num_iters=3, pad=1).double().train()
    p = problem
    const = torch.randn(6, dtype=torch.float64) * 0.5

    def refine(F_q, F_ref, const):
        params = {"dampingnet.const": const}
        args = (p.p3d, F_ref, p.W_ref, F_q, p.C_q, p.camera, T_init)
        pose = torch.func.functional_call(optimizer, params, args).pose
        return torch.cat([pose.R.flatten(1), pose.t], -1)

    inputs = (
        p.F_q.clone().requires_grad_(),
        p.F_ref.clone().requires_grad_(),
        const.requires_grad_(),
    )
    assert solve(optimizer, problem, T_init).num_valid.min() == 12
    assert torch.autograd.gradcheck(refine, inputs, eps=1e-6, atol=1e-5, fast_mode=True)


def test_damping_parameterisation_and_state_dict():
    optimizer = FeatureMetricLM()
    state = optimizer.state_dict()
    assert list(state) == ["dampingnet.const"] and torch.equal(
        state["dampingnet.const"], torch.zeros(6)
    )
    torch.testing.assert_close(optimizer.dampingnet(), torch.full((6,), 10**-0.5))
    const = torch.tensor([-20.0, 20.0, 0.0, 1.0, -1.0, 2.0])
    optimizer.load_state_dict({"dampingnet.const": const})
    expected = 10 ** (-6 + 11 * torch.sigmoid(const))
    torch.testing.assert_close(optimizer.dampingnet(), expected)
    assert optimizer.dampingnet()[0] > 1e-6 - 1e-9 and optimizer.dampingnet()[1] <= 1e5
    fixed = FeatureMetricLM(learned_damping=False, fixed_lambda=0.1)
    assert fixed.state_dict() == {} and list(fixed.parameters()) == []
    torch.testing.assert_close(fixed.dampingnet(), torch.full((6,), 0.1))


def test_fixed_damping_also_converges():
    problem = make_problem(batch=16, num_points=64, channels=8, seed=10)
    T_init = perturb(problem.q_from_world, 8, 0.4, seed=11)
    with torch.no_grad():
        result = solve(FeatureMetricLM(num_iters=40, learned_damping=False).eval(), problem, T_init)
    assert (reprojection_error(problem, result.pose) < 0.5).float().mean() >= 0.9


# torch's forward-mode decompositions call the deprecated torch.jit.script on first use
@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_autograd_jacobian_gives_the_same_solve():
    problem = make_problem(batch=2, num_points=40, channels=4, seed=12, dtype=torch.float64)
    T_init = perturb(problem.q_from_world, 5, 0.3, seed=13)
    analytic = solve(FeatureMetricLM(num_iters=5).double(), problem, T_init)
    naive = solve(
        FeatureMetricLM(num_iters=5, jacobian_fn=autograd_jacobian).double(), problem, T_init
    )
    torch.testing.assert_close(naive.pose.matrix(), analytic.pose.matrix(), atol=1e-10, rtol=1e-10)
    p3d_cam = T_init.transform(problem.p3d)
    J = autograd_jacobian(problem.camera, T_init, problem.p3d, p3d_cam)
    torch.testing.assert_close(J, analytic_jacobian(problem.camera, T_init, problem.p3d, p3d_cam))


def test_normal_equations_equal_the_full_jacobian_form():
    gen = torch.Generator().manual_seed(0)
    r, dF = torch.randn(2, 9, 5, generator=gen), torch.randn(2, 9, 5, 2, generator=gen)
    J_p2d, w = torch.randn(2, 9, 2, 6, generator=gen), torch.rand(2, 9, generator=gen)
    g, H = normal_equations(r.double(), dF.double(), J_p2d.double(), w.double())
    J = dF.double() @ J_p2d.double()  # (B, N, C, 6)
    torch.testing.assert_close(g, torch.einsum("bn,bncd,bnc->bd", w.double(), J, r.double()))
    torch.testing.assert_close(H, torch.einsum("bn,bncd,bnce->bde", w.double(), J, J))


def test_scaled_cauchy_formula():
    e = torch.tensor([0.0, 0.01, 1.0, 100.0], dtype=torch.float64)
    rho, drho = scaled_cauchy(e, 0.1)
    torch.testing.assert_close(rho, 0.02 * torch.log(1 + 50 * e))
    torch.testing.assert_close(drho, 1 / (1 + 50 * e))
    auto = torch.autograd.functional.jacobian(lambda x: scaled_cauchy(x)[0], e).diagonal()
    torch.testing.assert_close(auto, drho)


def test_step_is_the_damped_gauss_newton_step():
    problem = make_problem(batch=2, num_points=32, channels=4, seed=14, dtype=torch.float64)
    T_init = perturb(problem.q_from_world, 4, 0.2, seed=15)
    optimizer = FeatureMetricLM(num_iters=1).double()
    result = solve(optimizer, problem, T_init)
    r, dF, _, drho, w_unc, _, p3d_cam = optimizer._residuals(
        T_init,
        problem.p3d,
        problem.F_ref,
        problem.W_ref,
        problem.F_q,
        problem.C_q,
        problem.camera,
        None,
        True,
    )
    g, H = normal_equations(
        r, dF, analytic_jacobian(problem.camera, T_init, None, p3d_cam), drho * w_unc
    )
    lam = 10**-0.5
    H_damped = H + torch.diag_embed((lam * H.diagonal(dim1=-2, dim2=-1)).clamp(min=1e-6))
    delta = -torch.linalg.solve(H_damped, g)
    expected = T_init.retract(delta)
    torch.testing.assert_close(result.pose.matrix(), expected.matrix())


def test_bad_input_raises():
    problem = make_problem(batch=2, num_points=16, channels=4)
    p = problem
    optimizer = FeatureMetricLM()
    with pytest.raises(ValueError, match=r"F_ref must be \(2, 16, 4\)"):
        optimizer(p.p3d, p.F_ref[..., :3], p.W_ref, p.F_q, p.C_q, p.camera, p.q_from_world)
    with pytest.raises(ValueError, match=r"C_q must be \(2, 1, 60, 80\)"):
        optimizer(p.p3d, p.F_ref, p.W_ref, p.F_q, p.C_q[:, :, :4], p.camera, p.q_from_world)
    with pytest.raises(ValueError, match=r"T_init must have batch shape \(2,\)"):
        optimizer(p.p3d, p.F_ref, p.W_ref, p.F_q, p.C_q, p.camera, Pose.identity(3))
    with pytest.raises(ValueError, match="mask must be bool"):
        optimizer(
            p.p3d, p.F_ref, p.W_ref, p.F_q, p.C_q, p.camera, p.q_from_world, mask=torch.ones(2, 16)
        )
    with pytest.raises(ValueError, match=r"p3d must be \(B, N, 3\)"):
        optimizer(p.p3d[0], p.F_ref, p.W_ref, p.F_q, p.C_q, p.camera, p.q_from_world)
    with pytest.raises(ValueError, match="num_iters >= 1"):
        FeatureMetricLM(num_iters=0)
    with pytest.raises(ValueError, match="min < max"):
        FeatureMetricLM(log_range=(5, -6))
    assert math.isclose(FeatureMetricLM().dampingnet()[0].item(), 10**-0.5, rel_tol=1e-6)


def _tangent(pose: Pose, reference: Pose) -> torch.Tensor:
    """``delta`` (B, 6) with ``pose = reference.retract(delta)`` (translation first)."""
    d = pose @ reference.inv()
    cos = ((d.R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angle = torch.acos(cos)
    axis = torch.stack([d.R[:, 2, 1] - d.R[:, 1, 2], d.R[:, 0, 2] - d.R[:, 2, 0],
                        d.R[:, 1, 0] - d.R[:, 0, 1]], -1)  # fmt: skip
    w = axis * (angle / (2 * torch.sin(angle).clamp(min=1e-12)))[:, None]
    return torch.cat([d.t, w], -1)


def test_covariance_hessian_is_the_gauss_newton_hessian_of_finite_difference_jacobians():
    # H = sum_n w_n J_n^T J_n with J_n = dF_n @ dp2d_n/ddelta: the map gradients dF as the LM
    # takes them (interpolate's), the pixel Jacobian by central differences of the retraction
    problem = make_problem(batch=2, num_points=128, channels=8, seed=21, dtype=torch.float64)
    pose = perturb(problem.q_from_world, max_deg=1, max_dist=0.05, seed=22)  # non-zero residuals
    optimizer = FeatureMetricLM()
    p = problem
    system = optimizer.covariance(p, pose)
    inputs = (p.p3d, p.F_ref, p.W_ref, p.F_q, p.C_q, p.camera, None)
    r, dF, _, drho, w_unc, valid, _ = optimizer._residuals(pose, *inputs, True)
    eps, columns = 1e-6, []
    for k in range(6):
        step = torch.zeros(2, 6, dtype=torch.float64)
        step[:, k] = eps
        plus = p.camera.project(pose.retract(step).transform(p.p3d))[0]
        minus = p.camera.project(pose.retract(-step).transform(p.p3d))[0]
        columns.append((plus - minus) / (2 * eps))
    J = dF @ torch.stack(columns, -1)  # (B, N, C, 6)
    w = drho * w_unc
    H = torch.einsum("bn,bnci,bncj->bij", w, J, J)
    torch.testing.assert_close(system.hessian, H, rtol=1e-6, atol=1e-9)
    dof = 8 * torch.where(valid, drho, 0).sum(-1) - 6
    torch.testing.assert_close(system.sigma2, (w * r.square().sum(-1)).sum(-1) / dof)
    torch.testing.assert_close(
        system.covariance, system.sigma2[:, None, None] * torch.linalg.inv(H), rtol=1e-6, atol=0
    )
    assert (system.num_valid == valid.sum(-1)).all()


def test_covariance_predicts_the_spread_of_solutions_under_feature_noise():
    base = make_problem(batch=1, num_points=256, channels=16, seed=23, dtype=torch.float64)
    B, sigma = 128, 0.02
    gen = torch.Generator().manual_seed(24)
    expand = lambda x: x.expand(B, *x.shape[1:])  # noqa: E731
    F_ref = expand(base.F_ref) + sigma * torch.randn(B, *base.F_ref.shape[1:], generator=gen,
                                                     dtype=torch.float64)  # fmt: skip
    p3d, W_ref, F_q, C_q = (expand(x) for x in (base.p3d, base.W_ref, base.F_q, base.C_q))
    camera, truth = base.camera.expand(B), base.q_from_world.expand(B)
    optimizer = FeatureMetricLM(num_iters=30, grad_stop=0, dt_stop=0, dR_stop=0,
                                learned_damping=False, fixed_lambda=1e-6).eval()  # fmt: skip
    with torch.no_grad():
        result = optimizer(p3d, F_ref, W_ref, F_q, C_q, camera, truth)
    system = optimizer.covariance(LMLevel(p3d, F_ref, W_ref, F_q, C_q, camera), result.pose)
    assert not result.failed.any()
    # the residual variance per channel is the noise's
    assert (system.sigma2.sqrt() / sigma - 1).abs().max() < 0.15
    spread = _tangent(result.pose, truth).std(0)
    predicted = system.covariance.diagonal(dim1=-2, dim2=-1).mean(0).sqrt()
    ratio = spread / predicted
    assert ((ratio > 0.75) & (ratio < 1.33)).all(), ratio


def test_covariance_is_inf_where_the_system_is_singular():
    problem = make_problem(batch=2, num_points=64, channels=4, seed=25)
    F_q = problem.F_q.clone()
    F_q[1] = 0.5  # constant field: no information on the pose
    p = problem
    level = LMLevel(p.p3d, p.F_ref, p.W_ref, F_q, p.C_q, p.camera)
    system = FeatureMetricLM().covariance(level, p.q_from_world)
    assert torch.isfinite(system.covariance[0]).all() and torch.isinf(system.covariance[1]).all()
