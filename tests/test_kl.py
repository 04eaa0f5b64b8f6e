"""Closed-form KL terms of Eq. 10: mean-field (elementwise) and full-covariance."""
from __future__ import annotations

import pytest
import torch
from torch.distributions import MultivariateNormal, Normal, kl_divergence

from torchrl_qvirl.functional import CHOLESKY_JITTER, gaussian_kl, gaussian_kl_full

F64 = torch.float64


def _random_pd(n, generator, batch=(), extra=3):
    w = torch.randn(*batch, n, n + extra, generator=generator, dtype=F64)
    return w @ w.transpose(-1, -2) / (n + extra) + 0.05 * torch.eye(n, dtype=F64)


def test_gaussian_kl_vs_torch():
    gen = torch.Generator().manual_seed(0)
    loc = torch.randn(100, generator=gen, dtype=F64) * 3
    scale = torch.rand(100, generator=gen, dtype=F64) * 5 + 1e-3
    p_loc = torch.randn(100, generator=gen, dtype=F64)
    p_scale = torch.rand(100, generator=gen, dtype=F64) * 5 + 1e-3
    ours = gaussian_kl(loc, scale, p_loc, p_scale)
    ref = kl_divergence(Normal(loc, scale), Normal(p_loc, p_scale))
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-12)


def test_gaussian_kl_scalar_prior_broadcast_and_zero():
    loc = torch.tensor([[0.0, 1.0], [-2.0, 0.5]])
    scale = torch.tensor([[1.0, 0.5], [2.0, 1.0]])
    ours = gaussian_kl(loc, scale, 0.0, 2.0)
    ref = kl_divergence(Normal(loc, scale), Normal(torch.zeros(()), torch.full((), 2.0)))
    torch.testing.assert_close(ours, ref)
    assert ours.shape == (2, 2)
    assert ours.dtype == torch.float32
    # KL(p || p) = 0 and KL > 0 otherwise
    same = gaussian_kl(loc, scale, loc, scale)
    torch.testing.assert_close(same, torch.zeros_like(same), rtol=0, atol=1e-7)
    assert (ours > 0).all()


def test_gaussian_kl_full_vs_torch():
    """Against torch's MultivariateNormal KL. The library adds a relative jitter
    ε = 1e-6 · mean(diag) to both covariances: with that jitter applied by hand the results agree
    to rounding; without it the difference is first order in ε,
    |ΔKL| ≲ ½ ε_q |tr(Σ_p⁻¹) - tr(Σ_q⁻¹)| + ½ ε_p |tr(Σ_p⁻¹) - tr(Σ_p⁻¹ Σ_q Σ_p⁻¹)| + ...,
    which we bound by 10 ε (tr Σ_q⁻¹ + tr Σ_p⁻¹ + tr(Σ_p⁻¹ Σ_q Σ_p⁻¹))."""
    gen = torch.Generator().manual_seed(1)
    n, batch = 6, (5,)
    cov = _random_pd(n, gen, batch)
    prior_cov = _random_pd(n, gen, batch)
    loc = torch.randn(*batch, n, generator=gen, dtype=F64)
    prior_loc = torch.randn(*batch, n, generator=gen, dtype=F64)
    ours = gaussian_kl_full(loc, cov, prior_loc, prior_cov)
    assert ours.shape == batch

    eye = torch.eye(n, dtype=F64)

    def jitter(c):
        return c + CHOLESKY_JITTER * c.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None] * eye

    ref_jit = kl_divergence(MultivariateNormal(loc, jitter(cov)), MultivariateNormal(prior_loc, jitter(prior_cov)))
    torch.testing.assert_close(ours, ref_jit, rtol=1e-9, atol=1e-10)

    ref = kl_divergence(MultivariateNormal(loc, cov), MultivariateNormal(prior_loc, prior_cov))
    eps_q = CHOLESKY_JITTER * cov.diagonal(dim1=-2, dim2=-1).mean(-1)
    eps_p = CHOLESKY_JITTER * prior_cov.diagonal(dim1=-2, dim2=-1).mean(-1)
    inv_q, inv_p = torch.linalg.inv(cov), torch.linalg.inv(prior_cov)
    tr = lambda m: m.diagonal(dim1=-2, dim2=-1).sum(-1)  # noqa: E731
    bound = 10 * (eps_q + eps_p) * (tr(inv_q) + tr(inv_p) + tr(inv_p @ cov @ inv_p) + (inv_p @ (loc - prior_loc)[..., None]).pow(2).sum((-2, -1)))
    assert ((ours - ref).abs() <= bound).all(), ((ours - ref).abs(), bound)
    # the jitter is small but not zero: the first-order effect is visible
    assert ((ours - ref).abs() > 0).any()


def test_gaussian_kl_full_diagonal_equals_meanfield_sum():
    gen = torch.Generator().manual_seed(2)
    loc = torch.randn(8, generator=gen, dtype=F64)
    scale = torch.rand(8, generator=gen, dtype=F64) + 0.5
    p_scale = torch.rand(8, generator=gen, dtype=F64) + 0.5
    full = gaussian_kl_full(loc, torch.diag_embed(scale**2), 0.3, torch.diag_embed(p_scale**2))
    mf = gaussian_kl(loc, scale, 0.3, p_scale).sum()
    torch.testing.assert_close(full, mf, rtol=1e-5, atol=1e-6)


def test_gaussian_kl_full_float32_and_gradients():
    gen = torch.Generator().manual_seed(3)
    cov = _random_pd(4, gen).float().requires_grad_()
    loc = torch.randn(4, generator=gen).requires_grad_()
    out = gaussian_kl_full(loc, cov, 0.0, torch.eye(4))
    ref = kl_divergence(MultivariateNormal(loc.detach(), cov.detach()), MultivariateNormal(torch.zeros(4), torch.eye(4)))
    torch.testing.assert_close(out.detach(), ref, rtol=1e-4, atol=1e-4)
    out.backward()
    assert torch.isfinite(loc.grad).all() and torch.isfinite(cov.grad).all()
    # d KL / d μ = Σ_p⁻¹ (μ - μ_p) = μ for an identity prior
    torch.testing.assert_close(loc.grad, loc.detach(), rtol=1e-4, atol=1e-5)


def test_gaussian_kl_full_not_positive_definite():
    loc = torch.zeros(3, dtype=F64)
    bad = torch.tensor([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)  # eigenvalue -1
    good = torch.eye(3, dtype=F64)
    with pytest.raises(ValueError, match="cov is not positive definite"):
        gaussian_kl_full(loc, bad, 0.0, good)
    with pytest.raises(ValueError, match="prior_cov is not positive definite"):
        gaussian_kl_full(loc, good, 0.0, bad)
    with pytest.raises(ValueError, match="must be"):
        gaussian_kl_full(loc, torch.eye(2, dtype=F64), 0.0, good)
