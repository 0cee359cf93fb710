import math

import pytest
import torch

from dran_lightning.geometry import Camera, Pose
from dran_lightning.lit.losses import (
    contrastive_loss,
    dense_matching_loss,
    hardest_negatives,
    masked_mean,
    pose_recall,
    recall_at_k,
    relative_pose_error,
    reprojection_loss,
    robust_reprojection,
)

F, Z = 100.0, 5.0


def _scene(batch=2, n=50):
    camera = Camera(torch.tensor([[200.0, 160.0, F, F, 99.5, 79.5, 0, 0, 0, 0]] * batch))
    g = torch.Generator().manual_seed(0)
    xy = (torch.rand(batch, n, 2, generator=g) - 0.5) * 2.0
    p3d = torch.cat([xy, torch.full((batch, n, 1), Z)], -1)
    return camera, p3d, Pose.identity(batch)


def _shift(batch, pixels):
    """A pose moving every point at depth Z by ``pixels`` along x in the image."""
    t = torch.zeros(batch, 3)
    t[:, 0] = torch.as_tensor(pixels) * Z / F
    return Pose(torch.eye(3).expand(batch, 3, 3), t)


def test_robust_reprojection_limits_and_masked_mean():
    d = torch.tensor([0.0, 1e-3, 1000.0], dtype=torch.float64)
    out = robust_reprojection(d**2)
    assert out[0] == 0
    assert out[1] == pytest.approx(1e-6 / 4, rel=1e-3)
    assert out[2] == pytest.approx(1000.0 - 2.0, rel=1e-5)
    x = torch.tensor([[1.0, 3.0, 100.0], [5.0, 5.0, 5.0]])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    torch.testing.assert_close(masked_mean(x, mask), torch.tensor([2.0, 0.0]))


def test_reprojection_loss_matches_closed_form():
    camera, p3d, gt = _scene()
    levels = [_shift(2, 30.0), _shift(2, 8.0), _shift(2, 1.0)]
    out = reprojection_loss(camera, p3d, gt, _shift(2, 40.0), levels, strides=(16, 4, 1))
    expected = [math.sqrt(4 + d**2) - 2 for d in (30.0, 8.0, 1.0)]
    torch.testing.assert_close(out.per_level, torch.tensor([expected] * 2), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out.px, torch.tensor([[30.0, 8.0, 1.0]] * 2), rtol=1e-4, atol=1e-4)
    assert out.px_init[0].item() == pytest.approx(40.0, rel=1e-4)
    assert out.init[0].item() == pytest.approx(math.sqrt(4 + 1600) - 2, rel=1e-4)
    # All levels succeed (28 < 48, 6.1 < 12), so all three count, each / 3.
    assert out.total[0].item() == pytest.approx(sum(expected) / 3, rel=1e-4)
    assert not out.too_few.any()


def test_reprojection_loss_gates_on_previous_level_and_clamps():
    camera, p3d, gt = _scene()
    # Coarse level misses by 60 px (> 48 px threshold): the middle level does not count; it
    # misses by 20 px (> 12 px), so the fine one does not either. The coarse error is clamped.
    levels = [_shift(2, 60.0), _shift(2, 20.0), _shift(2, 5.0)]
    out = reprojection_loss(camera, p3d, gt, gt, levels, strides=(16, 4, 1))
    assert out.per_level[0, 0].item() == 50.0
    assert out.total[0].item() == pytest.approx(50.0 / 3, rel=1e-5)
    # Gating looks at the previous level only: the middle one succeeds, the fine one counts.
    levels = [_shift(2, 10.0), _shift(2, 0.0), _shift(2, 5.0)]
    out = reprojection_loss(camera, p3d, gt, gt, levels, strides=(16, 4, 1))
    expected = (math.sqrt(104) - 2 + 0.0 + math.sqrt(29) - 2) / 3
    assert out.total[1].item() == pytest.approx(expected, rel=1e-4)


def test_reprojection_loss_zero_for_too_few_points():
    camera, p3d, gt = _scene()
    p3d = p3d.clone()
    p3d[0, :, 2] = -1.0  # sample 0: every point behind the camera
    out = reprojection_loss(camera, p3d, gt, gt, [_shift(2, 3.0)], strides=(1,))
    assert out.too_few.tolist() == [True, False]
    assert out.total[0] == 0 and out.total[1] > 0
    assert torch.isfinite(out.total).all()
    with pytest.raises(ValueError, match="one stride per level"):
        reprojection_loss(camera, p3d, gt, gt, [gt, gt], strides=(1,))


def test_reprojection_loss_gradient_reaches_the_pose():
    camera, p3d, gt = _scene(batch=1)
    t = torch.tensor([[0.2, 0.0, 0.0]], requires_grad=True)
    pose = Pose(torch.eye(3)[None], t)
    out = reprojection_loss(camera, p3d, gt, gt, [pose], strides=(1,))
    out.total.sum().backward()
    # d/dtx of sqrt(4 + (F tx / Z)^2) - 2 with F tx / Z = 4 px.
    d = 0.2 * F / Z
    assert t.grad[0, 0].item() == pytest.approx(d / math.sqrt(4 + d**2) * F / Z, rel=1e-4)


def test_relative_pose_error_and_recall():
    gt = Pose(torch.eye(3).expand(2, 3, 3), torch.tensor([[2.0, 0, 0], [0, 0, 4.0]]))
    # Sample 0: rotated by 5 deg and moved 0.2 after the ground truth; sample 1: exact.
    delta = Pose.from_aa(
        torch.tensor([[0.0, math.radians(5.0), 0.0], [0.0, 0.0, 0.0]]),
        torch.tensor([[0.0, 0.2, 0.0], [0.0, 0.0, 0.0]]),
    )
    err = relative_pose_error(delta @ gt, gt)
    torch.testing.assert_close(err.R_deg, torch.tensor([5.0, 0.0]), atol=2e-2, rtol=0)
    torch.testing.assert_close(err.t_rel, torch.tensor([0.2 / 2.0, 0.0]), atol=1e-5, rtol=0)
    recall = pose_recall(err, [(1.0, 0.5), (10.0, 0.5), (10.0, 0.05)])
    assert [r.item() for r in recall.values()] == [0.5, 1.0, 0.5]


def test_contrastive_loss_closed_form():
    q = torch.tensor([[1.0, 0.0]])
    others = torch.tensor([[[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]]])
    positive = torch.tensor([[True, False, False]])
    # d = sqrt(2) for the first two, 0 for the third: 0.5*2 + 0 (beyond the margin) + 0.5*0.49
    loss = contrastive_loss(q, others, positive, margin=0.7)
    assert loss.item() == pytest.approx(1.0 + 0.5 * 0.49, rel=1e-6)


def test_hardest_negatives_and_recall_at_k():
    q = torch.nn.functional.normalize(torch.tensor([[1.0, 0.1], [0.0, 1.0]]), dim=-1)
    cand = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.9, 0.5], [0.0, 1.0]]), dim=-1)
    valid = torch.tensor([[False, True, True], [True, True, False]])
    idx = hardest_negatives(q, cand, valid, k=2)
    assert idx.tolist() == [[1, 2], [1, 0]]
    with pytest.raises(ValueError, match="needs 3 negatives"):
        hardest_negatives(q, cand, valid, k=3)
    places = torch.tensor([7, 8, 9])
    assert recall_at_k(q, cand, torch.tensor([7, 9]), places, k=1).item() == 1.0
    assert recall_at_k(q, cand, torch.tensor([8, 8]), places, k=1).item() == 0.0
    assert recall_at_k(q, cand, torch.tensor([8, 8]), places, k=2).item() == 1.0


def test_dense_matching_loss_rewards_the_target_cell():
    h, w, C = 4, 5, 8
    g = torch.Generator().manual_seed(0)
    query = torch.nn.functional.normalize(torch.randn(1, C, h, w, generator=g), dim=1)
    target = torch.tensor([[[1.0, 2.0], [4.2, 0.4], [7.0, 1.0]]])  # the last is outside the map
    cells = target.round().long().clamp(max=torch.tensor([w - 1, h - 1]))
    exact = query[0, :, cells[0, :, 1], cells[0, :, 0]].T[None]  # descriptors of the targets
    valid = torch.ones(1, 3, dtype=torch.bool)
    good = dense_matching_loss(exact, query, target, valid, temperature=0.01)
    bad = dense_matching_loss(-exact, query, target, valid, temperature=0.01)
    assert good.accuracy.item() == 1.0 and bad.accuracy.item() == 0.0
    assert good.loss.item() < 0.1 < bad.loss.item()
    # Only the two points inside the map count: the loss is their mean cross-entropy.
    logits = exact[0, :2] @ query[0].flatten(1) / 0.01
    ce = torch.nn.functional.cross_entropy(logits, torch.tensor([2 * w + 1, 0 * w + 4]))
    assert good.loss.item() == pytest.approx(ce.item(), rel=1e-5)
