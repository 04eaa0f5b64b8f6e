"""Eq. 9 (``functional.meanfield_log_prob``): the mean-field approximation of the Gaussian-softmax
integral p(a|s) = E_{Q ~ N(μ, Σ)}[softmax(αQ)_a] (Sec. 3.3, App. E.2)."""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_qvirl.functional import PROBIT_CONSTANT, meanfield_log_prob, meanfield_log_prob_at

F64 = torch.float64


def _corr_matrix(rho: torch.Tensor) -> torch.Tensor:
    """[G] correlations -> [G, 2, 2] correlation matrices."""
    corr = torch.eye(2, dtype=F64).repeat(rho.shape[0], 1, 1)
    corr[:, 0, 1] = rho
    corr[:, 1, 0] = rho
    return corr


def mc_softmax_prob(loc, scale, corr, alpha, num_samples, generator, chunk=25_000):
    """Monte Carlo E[softmax(αQ)] with Q ~ N(loc, diag(scale) corr diag(scale)).

    ``loc``/``scale`` ``[G, A]``, ``corr`` ``[G, A, A]``; returns (mean ``[G, A]``, standard error
    ``[G, A]``). The same standard-normal draws are reused across the G settings (common random
    numbers); each setting is still an unbiased estimate from ``num_samples`` samples.
    """
    cov = scale.unsqueeze(-1) * scale.unsqueeze(-2) * corr
    chol = torch.linalg.cholesky(cov)  # [G, A, A]
    num_actions = loc.shape[-1]
    total = torch.zeros_like(loc)
    total_sq = torch.zeros_like(loc)
    done = 0
    while done < num_samples:
        n = min(chunk, num_samples - done)
        z = torch.randn(n, num_actions, generator=generator, dtype=F64)
        q = loc + torch.einsum("gij,nj->ngi", chol, z)  # [n, G, A]
        if num_actions == 2:
            # softmax over two entries, written as a sigmoid (identical, and faster for A = 2).
            p0 = torch.sigmoid(alpha * (q[..., 0] - q[..., 1]))
            p = torch.stack([p0, 1.0 - p0], dim=-1)
        else:
            p = torch.softmax(alpha * q, dim=-1)
        total += p.sum(0)
        total_sq += p.pow(2).sum(0)
        done += n
    mean = total / num_samples
    var = (total_sq / num_samples - mean.pow(2)).clamp_min(0.0)
    return mean, (var / num_samples).sqrt()


# ------------------------------------------------------------------ App. E.2, Figure 6
NUM_MC = 100_000


def _figure6_left():
    mu1 = torch.linspace(-3.0, 3.0, 25, dtype=F64)
    rows = [(m, s, 0.0) for s in (0.5, 1.0, 2.0) for m in mu1.tolist()]
    return torch.tensor(rows, dtype=F64)


def _figure6_right():
    rho = torch.linspace(-0.9, 0.95, 20, dtype=F64)
    rows = [(m, 1.0, r) for m in (-1.0, 0.0, 1.0) for r in rho.tolist()]
    return torch.tensor(rows, dtype=F64)


def _figure6_errors(grid, seed):
    """|p_Eq9(a1) - p_MC(a1)|, the MC standard error, and |softmax(αμ)_1 - p_MC(a1)| on a grid
    of (μ1, σ1, corr) with Q2 ~ N(0, 1), α = 1."""
    zeros, ones = torch.zeros(grid.shape[0], dtype=F64), torch.ones(grid.shape[0], dtype=F64)
    loc = torch.stack([grid[:, 0], zeros], -1)
    scale = torch.stack([grid[:, 1], ones], -1)
    corr = _corr_matrix(grid[:, 2])
    gen = torch.Generator().manual_seed(seed)
    p_mc, se = mc_softmax_prob(loc, scale, corr, 1.0, NUM_MC, gen)
    p_approx = meanfield_log_prob(loc, scale, corr, alpha=1.0).exp()
    p_naive = torch.softmax(loc, -1)  # plug-in softmax(αμ), ignoring the posterior uncertainty
    return (p_approx[:, 0] - p_mc[:, 0]).abs(), se[:, 0], (p_naive[:, 0] - p_mc[:, 0]).abs()


def test_eq9_figure6_left_panel_vs_monte_carlo():
    """Fig. 6 left: μ1 ∈ linspace(-3, 3, 25), σ1 ∈ {0.5, 1, 2}, corr 0, Q2 ~ N(0, 1), α = 1.

    Measured with 1e5 float64 MC samples (seed 0; MC standard error ≤ 1.0e-3 per point):
    max abs error in p(a1) ≈ 0.0190 (at μ1 = 2, σ1 = 2), mean ≈ 0.0103 (with 2e5 samples:
    0.0192 / 0.0103). Bounds: max < 0.025, mean < 0.014. Ignoring the uncertainty
    (softmax(αμ)) would be off by up to ≈ 0.1.
    """
    grid = _figure6_left()
    err, se, naive_err = _figure6_errors(grid, seed=0)
    assert se.max() < 1.5e-3  # the MC reference is precise enough to resolve the band
    print(f"Fig.6 left: max abs err {err.max():.4f}, mean {err.mean():.4f}")
    assert err.max() < 0.025
    assert err.mean() < 0.014
    assert naive_err.max() > 3 * err.max()


def test_eq9_figure6_right_panel_vs_monte_carlo():
    """Fig. 6 right: σ1 = 1, corr ∈ linspace(-0.9, 0.95, 20), μ1 ∈ {-1, 0, 1}, Q2 ~ N(0, 1), α = 1.

    Measured with 1e5 float64 MC samples (seed 1; MC standard error ≤ 1.0e-3 per point):
    max abs error in p(a1) ≈ 0.0148 (at μ1 = -1, corr ≈ -0.80), mean ≈ 0.0075 (with 2e5
    samples: 0.0144 / 0.0074); the error grows as the correlation decreases, as App. E.2
    reports. Bounds: max < 0.02, mean < 0.01.
    """
    grid = _figure6_right()
    err, se, naive_err = _figure6_errors(grid, seed=1)
    assert se.max() < 1.5e-3
    print(f"Fig.6 right: max abs err {err.max():.4f}, mean {err.mean():.4f}")
    assert err.max() < 0.02
    assert err.mean() < 0.01
    assert naive_err.max() > 3 * err.max()
    # "it gets worse as correlation decreases": compare the most anti-correlated and most
    # correlated settings (μ1 ≠ 0; at μ1 = 0 both are exactly 1/2 by symmetry).
    rho = grid[:, 2]
    nonzero_mean = grid[:, 0] != 0
    low = err[nonzero_mean & (rho == rho.min())].mean()
    high = err[nonzero_mean & (rho == rho.max())].mean()
    assert low > high


def test_eq9_two_actions_closed_form():
    """For two actions Eq. 9 is a probit-style sigmoid: p(a1) = σ(αΔμ / sqrt(1 + 3π⁻² α² v))."""
    gen = torch.Generator().manual_seed(3)
    loc = torch.randn(50, 2, generator=gen, dtype=F64) * 2
    scale = torch.rand(50, 2, generator=gen, dtype=F64) * 2 + 0.01
    rho = torch.rand(50, generator=gen, dtype=F64) * 2 - 1
    alpha = 1.7
    out = meanfield_log_prob(loc, scale, _corr_matrix(rho), alpha).exp()
    v = scale[:, 0] ** 2 + scale[:, 1] ** 2 - 2 * scale[:, 0] * scale[:, 1] * rho
    expected = torch.sigmoid(alpha * (loc[:, 0] - loc[:, 1]) / torch.sqrt(1 + 3 / math.pi**2 * alpha**2 * v))
    torch.testing.assert_close(out[:, 0], expected, rtol=1e-12, atol=1e-12)
    # With two actions the approximation is normalised exactly.
    torch.testing.assert_close(out.sum(-1), torch.ones(50, dtype=F64), rtol=0, atol=1e-12)
    assert PROBIT_CONSTANT == pytest.approx(3 / math.pi**2)


# ------------------------------------------------------------------ exactness checks
@pytest.mark.parametrize("scale_value", [0.0, 1e-12])
@pytest.mark.parametrize("alpha", [0.3, 1.0, 5.0])
def test_eq9_zero_scale_is_log_softmax(scale_value, alpha):
    """σ → 0: the posterior is a point mass and Eq. 9 is exactly log softmax(αμ)."""
    gen = torch.Generator().manual_seed(4)
    loc = torch.randn(7, 4, generator=gen, dtype=F64) * 3
    scale = torch.full_like(loc, scale_value)
    corr = torch.eye(4, dtype=F64).expand(7, 4, 4) * 0.5 + 0.5 * torch.rand(7, 4, 4, generator=gen, dtype=F64)
    corr = 0.5 * (corr + corr.transpose(-1, -2))
    corr.diagonal(dim1=-2, dim2=-1).fill_(1.0)
    out = meanfield_log_prob(loc, scale, corr, alpha)
    torch.testing.assert_close(out, torch.log_softmax(alpha * loc, -1), rtol=0, atol=1e-10)


def test_eq9_perfect_correlation_equal_scales_is_exact():
    """Identical embeddings (k = 1) and equal σ: Q(s,·) = μ + σz·1, so softmax(αQ) = softmax(αμ)
    for every sample and the true likelihood equals Eq. 9 exactly."""
    loc = torch.tensor([[0.3, -1.2, 2.0, 0.0]], dtype=F64)
    scale = torch.full_like(loc, 3.7)
    corr = torch.ones(1, 4, 4, dtype=F64)
    out = meanfield_log_prob(loc, scale, corr, alpha=2.0)
    torch.testing.assert_close(out, torch.log_softmax(2.0 * loc, -1), rtol=0, atol=1e-12)


def test_eq9_single_action_is_zero():
    loc = torch.randn(5, 1, dtype=F64) * 10
    scale = torch.rand(5, 1, dtype=F64) * 10
    corr = torch.ones(5, 1, 1, dtype=F64)
    out = meanfield_log_prob(loc, scale, corr, alpha=3.0)
    assert out.shape == (5, 1)
    assert torch.equal(out, torch.zeros_like(out))


def _random_corr(batch, n, generator):
    w = torch.randn(batch, n, n + 2, generator=generator, dtype=F64)
    c = w @ w.transpose(-1, -2)
    d = c.diagonal(dim1=-2, dim2=-1).sqrt()
    return c / (d.unsqueeze(-1) * d.unsqueeze(-2))


def test_eq9_many_actions_vs_monte_carlo():
    """A = 5 actions, random μ, σ ∈ [0.1, 2], random correlation matrices, α = 1 (6 settings).

    Measured with 1e5 float64 MC samples (seed 1): max abs error in probability ≈ 0.065,
    mean ≈ 0.018 (plug-in softmax(αμ): 0.096 / 0.029), sum of approximate probabilities off by
    ≤ 0.004. Bounds: 0.08 / 0.025 / 0.01, and better on average than the plug-in.
    """
    gen = torch.Generator().manual_seed(1)
    num_actions, settings = 5, 6
    loc = torch.randn(settings, num_actions, generator=gen, dtype=F64) * 1.5
    scale = torch.rand(settings, num_actions, generator=gen, dtype=F64) * 1.9 + 0.1
    corr = _random_corr(settings, num_actions, gen)
    p_mc, se = mc_softmax_prob(loc, scale, corr, 1.0, NUM_MC, gen)
    assert se.max() < 1.5e-3
    p_approx = meanfield_log_prob(loc, scale, corr, alpha=1.0).exp()
    err = (p_approx - p_mc).abs()
    print(f"A=5: max abs err {err.max():.4f}, mean {err.mean():.4f}")
    assert err.max() < 0.08
    assert err.mean() < 0.025
    assert (p_approx.sum(-1) - 1).abs().max() < 0.01
    naive_err = (torch.softmax(loc, -1) - p_mc).abs()
    assert err.mean() < naive_err.mean()


# ------------------------------------------------------------------ structure and errors
def test_eq9_broadcast_batch_and_permutation_equivariance():
    gen = torch.Generator().manual_seed(5)
    loc = torch.randn(2, 3, 4, generator=gen, dtype=F64)
    scale = torch.rand(2, 3, 4, generator=gen, dtype=F64) + 0.1
    corr = _random_corr(6, 4, gen).reshape(2, 3, 4, 4)
    out = meanfield_log_prob(loc, scale, corr, alpha=1.3)
    assert out.shape == (2, 3, 4)
    # batch elements are independent
    torch.testing.assert_close(out[1, 2], meanfield_log_prob(loc[1, 2], scale[1, 2], corr[1, 2], alpha=1.3))
    # permuting actions permutes the output
    perm = torch.tensor([2, 0, 3, 1])
    out_p = meanfield_log_prob(loc[..., perm], scale[..., perm], corr[..., perm, :][..., perm], alpha=1.3)
    torch.testing.assert_close(out_p, out[..., perm])
    # adding a constant to all μ leaves the likelihood unchanged
    torch.testing.assert_close(meanfield_log_prob(loc + 10.0, scale, corr, alpha=1.3), out)


def test_eq9_more_uncertainty_flattens_the_likelihood():
    loc = torch.tensor([1.0, 0.0], dtype=F64)
    corr = torch.eye(2, dtype=F64)
    probs = [meanfield_log_prob(loc, torch.full((2,), s, dtype=F64), corr).exp()[0] for s in (0.0, 0.5, 1.0, 3.0)]
    assert all(a > b for a, b in zip(probs, probs[1:]))
    assert all(p > 0.5 for p in probs)


def test_eq9_invalid_inputs():
    loc, scale, corr = torch.zeros(3), torch.ones(3), torch.eye(3)
    with pytest.raises(ValueError, match="must match"):
        meanfield_log_prob(loc, torch.ones(2), corr)
    with pytest.raises(ValueError, match="corr"):
        meanfield_log_prob(loc, scale, torch.eye(2))
    with pytest.raises(ValueError, match="alpha"):
        meanfield_log_prob(loc, scale, corr, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        meanfield_log_prob(loc, scale, corr, alpha=-1.0)


def test_eq9_single_row_matches_full_matrix_values_and_gradients():
    """meanfield_log_prob_at (O(A), used by the loss) is the chosen row of the O(A²) form."""
    gen = torch.Generator().manual_seed(5)
    loc = torch.randn(6, 9, generator=gen, dtype=torch.float64, requires_grad=True)
    scale = (0.5 * torch.randn(6, 9, generator=gen, dtype=torch.float64)).exp().requires_grad_()
    emb = torch.randn(6, 9, 3, generator=gen, dtype=torch.float64)
    corr = torch.exp(-0.5 * (emb.unsqueeze(-2) - emb.unsqueeze(-3)).pow(2).sum(-1))
    index = torch.randint(9, (6,), generator=gen)
    full = meanfield_log_prob(loc, scale, corr, alpha=1.7).gather(-1, index[:, None]).squeeze(-1)
    row = corr.gather(-2, index[:, None, None].expand(6, 1, 9)).squeeze(-2)
    one = meanfield_log_prob_at(loc, scale, row, index, alpha=1.7)
    torch.testing.assert_close(one, full)
    g_full = torch.autograd.grad(full.sum(), (loc, scale))
    g_one = torch.autograd.grad(one.sum(), (loc, scale))
    for a, b in zip(g_full, g_one):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="index"):
        meanfield_log_prob_at(loc, scale, row, index[:3])
    with pytest.raises(ValueError, match="must match"):
        meanfield_log_prob_at(loc, scale, row[:, :4], index)
