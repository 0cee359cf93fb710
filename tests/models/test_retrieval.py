"""GeM, whitening (cirtorch Lw, PCA fitted on database descriptors), multi-scale descriptors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dran_lightning.io.whitening_file import read_whitening_file
from dran_lightning.models import (
    MULTISCALE,
    DRANNet,
    GeM,
    apply_whitening,
    fit_pca_lw,
    fit_pca_whitening,
    l2n,
    whitening_from_lw,
)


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


def reference_pcawhitenlearn(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """docs/reference.md §8.1: m = mean; eig of ((Xc Xc^T + its transpose) / 2N), descending;
    P = L^-1/2 E^T."""
    m = x.mean(axis=0, keepdims=True).T
    centred = x.T - m
    cov = centred @ centred.T
    cov = (cov + cov.T) / (2 * x.shape[0])
    eigvals, eigvecs = np.linalg.eig(cov)
    order = np.argsort(eigvals)[::-1]
    eigvals, eigvecs = eigvals[order], eigvecs[:, order]
    return m, np.diag(eigvals**-0.5) @ eigvecs.T


def test_pca_whitening_with_all_dimensions_is_the_reference_formula():
    generator = torch.Generator().manual_seed(4)
    mixing = torch.randn(12, 12, generator=generator, dtype=torch.float64)
    x = torch.randn(400, 12, generator=generator, dtype=torch.float64) @ mixing + 0.5
    m_ref, P_ref = reference_pcawhitenlearn(x.numpy())
    m, P = fit_pca_lw(x, dim=12)
    assert m.shape == (12, 1) and P.shape == (12, 12) and P.dtype == torch.float64
    np.testing.assert_allclose(m.numpy(), m_ref, rtol=1e-12, atol=1e-12)
    signs = np.sign((P.numpy() * P_ref).sum(axis=1, keepdims=True))  # eigenvectors up to sign
    np.testing.assert_allclose(P.numpy() * signs, P_ref, rtol=1e-7, atol=1e-9)
    # the whitened, L2-normalised descriptors have the reference's dot products
    queries = torch.randn(5, 12, generator=generator, dtype=torch.float64) @ mixing
    ours = apply_whitening(torch.cat([x[:20], queries]), *whitening_from_lw(m, P))
    white = (P_ref @ (np.concatenate([x[:20], queries]).T - m_ref)).T
    white /= np.linalg.norm(white, axis=1, keepdims=True) + 1e-6
    np.testing.assert_allclose((ours @ ours.T).numpy(), white @ white.T, rtol=0, atol=1e-5)
    weight, bias = fit_pca_whitening(x, dim=12)
    torch.testing.assert_close((weight, bias), whitening_from_lw(m, P))


def test_multiscale_descriptor_with_an_lw_whitening_from_a_file(tmp_path):
    assert MULTISCALE == (1, 1 / math.sqrt(2), 1 / 2)  # cirtorch's list, bit for bit
    net = DRANNet(width=0.125).eval()
    x = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        plain = net(x, outputs=("global",), scales=MULTISCALE).global_descriptor.double()
    rng = np.random.default_rng(6)
    m, P = rng.normal(size=(64, 1)), rng.normal(size=(64, 64))
    torch.save({"m": m, "P": P}, tmp_path / "sfm120k_whiten_ms.pth")  # the cirtorch file layout
    net.embedding.set_whitening(
        *whitening_from_lw(*read_whitening_file(tmp_path / "sfm120k_whiten_ms.pth"))
    )
    with torch.no_grad():
        white = net(x, outputs=("global",), scales=MULTISCALE).global_descriptor
    # docs/reference.md §2.12: whitenapply = P (x - m), then L2N
    expected = (P @ (plain.numpy().T - m)).T
    expected /= np.linalg.norm(expected, axis=1, keepdims=True) + 1e-6
    np.testing.assert_allclose(white.numpy(), expected, rtol=0, atol=2e-6)


def test_regional_descriptor_is_the_gem_of_each_quarter():
    from dran_lightning.models.retrieval import regional_descriptor

    g = torch.Generator().manual_seed(0)
    hc = torch.rand(2, 6, 5, 7, generator=g)  # odd sizes: rows split at 2, columns at 3
    out = regional_descriptor(hc, p=3.0)
    assert out.shape == (2, 24)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    quarters = [hc[..., :2, :3], hc[..., :2, 3:], hc[..., 2:, :3], hc[..., 2:, 3:]]
    for k, q in enumerate(quarters):
        gem = (q**3).mean(dim=(-2, -1)) ** (1 / 3)
        expected = gem / gem.norm(dim=1, keepdim=True) / 2
        torch.testing.assert_close(out[:, 6 * k : 6 * (k + 1)], expected)
    # the quarters keep where things are: a mirrored map gives another descriptor
    assert (out - regional_descriptor(hc.flip(-1))).abs().max() > 0.05
    with pytest.raises(ValueError, match="h, w >= 2"):
        regional_descriptor(torch.rand(1, 6, 1, 7))
