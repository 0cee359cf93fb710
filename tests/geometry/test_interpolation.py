import pytest
import torch
from kornia.filters import spatial_gradient

from dran_lightning.geometry import interpolate


def linear_field(height=20, width=30):
    y, x = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    return torch.stack([3 * x - 2 * y + 1, 0.5 * x + 4 * y])[None]  # (1, 2, H, W)


def test_values_exact_at_pixels_and_bilinear_on_linear_fields():
    fmap = linear_field()
    p2d = torch.tensor([[[3.0, 5.0], [10.25, 7.5], [28.9, 18.1]]], dtype=torch.float64)
    values, valid, grads = interpolate(fmap, p2d, pad=1)
    assert grads is None and values.shape == (1, 3, 2)
    x, y = p2d[0].unbind(-1)
    expected = torch.stack([3 * x - 2 * y + 1, 0.5 * x + 4 * y], -1)[None]
    torch.testing.assert_close(values, expected)
    assert valid.tolist() == [[True, True, False]]  # x = 28.9 > W - 1 - pad = 28


def test_gradients_exact_on_linear_field():
    p2d = torch.rand(1, 50, 2, dtype=torch.float64) * torch.tensor([26.0, 16.0]) + 1.5
    _, _, grads = interpolate(linear_field(), p2d, pad=1, return_gradients=True)
    expected = torch.tensor([[3.0, -2.0], [0.5, 4.0]], dtype=torch.float64).expand(1, 50, 2, 2)
    torch.testing.assert_close(grads, expected)


def test_gradients_match_finite_differences_of_a_smooth_field():
    H, W = 40, 50
    y, x = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    a, b = 0.11, 0.07
    fmap = torch.sin(a * x + b * y)[None, None].expand(2, 3, H, W).contiguous()
    p2d = torch.rand(2, 100, 2, dtype=torch.float64) * torch.tensor([W - 5.0, H - 5.0]) + 2
    _, valid, grads = interpolate(fmap, p2d, pad=2, return_gradients=True)
    assert valid.all() and grads.shape == (2, 100, 3, 2)
    phase = a * p2d[..., 0] + b * p2d[..., 1]
    d_true = torch.stack([a * torch.cos(phase), b * torch.cos(phase)], -1)[:, :, None]
    # central differences over +-1 px of a bilinear field: O(a^2) relative error (a 2x scale
    # error, the classic spatial_gradient(normalized=False) mistake, would be 100%)
    assert (grads - d_true).abs().max() < 5e-3 * a
    # and they equal sampling kornia's normalized "diff" gradient of the map
    kornia_grads = spatial_gradient(fmap, mode="diff", normalized=True)  # (B, C, 2, H, W)
    sampled, _, _ = interpolate(kornia_grads.flatten(1, 2), p2d, pad=2)
    torch.testing.assert_close(grads, sampled.unflatten(-1, (3, 2)))


def test_validity_pad_and_batch_and_dtype():
    fmap = torch.randn(3, 4, 10, 12)
    p2d = torch.tensor([[2.0, 2.0], [1.99, 5.0], [9.0, 7.0], [9.01, 7.0], [5.0, 7.01]])
    _, valid, _ = interpolate(fmap, p2d.expand(3, -1, -1).double(), pad=2)
    assert valid.tolist() == [[True, False, True, False, False]] * 3
    values, _, grads = interpolate(fmap, p2d.expand(3, -1, -1), pad=0, return_gradients=True)
    assert values.dtype == torch.float32 and grads.dtype == torch.float32


def test_bad_input_raises():
    with pytest.raises(ValueError, match=r"fmap \(B, C, H, W\) and p2d \(B, N, 2\)"):
        interpolate(torch.zeros(1, 2, 5, 5), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match=r"p2d \(B, N, 2\)"):
        interpolate(torch.zeros(1, 2, 5, 5), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="pad >= 0"):
        interpolate(torch.zeros(1, 2, 5, 5), torch.zeros(1, 3, 2), pad=-1)
