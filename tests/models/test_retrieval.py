"""GeM, whitening (cirtorch Lw, PCA fitted on database descriptors) and its use in DRANNet."""

from __future__ import annotations

import pytest
import torch

from dran_lightning.models import DRANNet, GeM, fit_pca_whitening, l2n, whitening_from_lw


def test_gem_limits():
    x = torch.rand(2, 5, 4, 3) + 0.1
    gem = GeM()
    with torch.no_grad():
        gem.p.fill_(1.0)
        torch.testing.assert_close(gem(x), x.mean((-2, -1)))
        gem.p.fill_(3.0)
        g3 = gem(x)
    assert (g3 >= x.mean((-2, -1)) - 1e-6).all() and (g3 <= x.amax((-2, -1)) + 1e-6).all()
    torch.testing.assert_close(gem(torch.zeros(1, 2, 3, 3)), torch.full((1, 2), 1e-6))


def test_pca_whitening_decorrelates_database():
    generator = torch.Generator().manual_seed(0)
    mixing = torch.randn(8, 8, generator=generator)
    x = torch.randn(500, 8, generator=generator) @ mixing + 3.0
    weight, bias = fit_pca_whitening(x)
    assert weight.shape == (8, 8) and bias.shape == (8,)
    y = x.double() @ weight.double().T + bias.double()
    torch.testing.assert_close(y.mean(0), torch.zeros(8, dtype=torch.float64), atol=1e-5, rtol=0)
    cov = y.T @ y / len(y)
    torch.testing.assert_close(cov, torch.eye(8, dtype=torch.float64), atol=1e-4, rtol=0)


def test_pca_whitening_with_fewer_images_than_dimensions():
    x = torch.randn(5, 16, generator=torch.Generator().manual_seed(1))
    weight, bias = fit_pca_whitening(x)
    assert weight.shape == (4, 16)
    assert torch.isfinite(weight).all() and torch.isfinite(bias).all()
    y = x.double() @ weight.double().T + bias.double()
    torch.testing.assert_close(y.T @ y / 5, torch.eye(4, dtype=torch.float64), atol=1e-4, rtol=0)
    shrunk, _ = fit_pca_whitening(x, shrinkage=1.0)
    assert shrunk.norm() < weight.norm()
    full, _ = fit_pca_whitening(x, dim=16, shrinkage=0.1)
    assert full.shape == (16, 16) and torch.isfinite(full).all()
    with pytest.raises(ValueError, match="N >= 2"):
        fit_pca_whitening(x[:1])
    with pytest.raises(ValueError, match="dim must be in"):
        fit_pca_whitening(x, dim=17)


def test_lw_conversion_is_p_times_x_minus_m():
    generator = torch.Generator().manual_seed(2)
    m, P = torch.randn(6, 1, generator=generator), torch.randn(6, 6, generator=generator)
    weight, bias = whitening_from_lw(m.numpy(), P.numpy())
    x = torch.randn(3, 6, generator=generator)
    torch.testing.assert_close(x @ weight.T + bias, (P @ (x.T - m)).T, rtol=1e-5, atol=1e-5)


def test_network_applies_installed_whitening():
    net = DRANNet(width=0.125).eval()
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        plain = net(x, outputs=("global",)).global_descriptor
    weight, bias = torch.randn(16, 64), torch.randn(16)
    net.embedding.set_whitening(weight, bias)
    assert net.descriptor_dim == 16 and net.config["whitening_dim"] == 16
    assert {"embedding.whiten.weight", "embedding.whiten.bias"} <= set(net.state_dict())
    with torch.no_grad():
        white = net(x, outputs=("global",)).global_descriptor
    torch.testing.assert_close(white, l2n(plain @ weight.T + bias), rtol=1e-5, atol=1e-6)
    rebuilt = DRANNet(**net.config)
    rebuilt.load_state_dict(net.state_dict())
    with pytest.raises(ValueError, match=r"\(D_out, 64\)"):
        net.embedding.set_whitening(torch.randn(16, 32))
    net.embedding.set_whitening(None)
    assert net.descriptor_dim == 64 and "embedding.whiten.weight" not in net.state_dict()
