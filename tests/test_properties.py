"""Property tests: finite values and finite gradients on extreme inputs."""
from __future__ import annotations

import math

import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from torchrl_qvirl.functional import gaussian_kl, meanfield_log_prob, reward_moments
from torchrl_qvirl.modules import RBFKernel

SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)

log_scales = st.floats(min_value=math.log(1e-6), max_value=math.log(1e4))
locs = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
alphas = st.floats(min_value=1e-2, max_value=100.0)
# correlations up to exactly 1.0 (sampled often), including exact -1 and 0
corrs = st.one_of(st.just(1.0), st.just(0.0), st.just(-1.0), st.floats(min_value=-1.0, max_value=1.0))
dtypes = st.sampled_from([torch.float32, torch.float64])
gammas = st.one_of(st.just(0.0), st.just(0.999), st.floats(min_value=0.01, max_value=0.999))


def _finite(*tensors):
    return all(bool(torch.isfinite(t).all()) for t in tensors)


@st.composite
def posteriors(draw, max_actions=5):
    num_actions = draw(st.integers(min_value=1, max_value=max_actions))
    dtype = draw(dtypes)
    loc = [draw(locs) for _ in range(num_actions)]
    scale = [math.exp(draw(log_scales)) for _ in range(num_actions)]
    rho = draw(corrs)
    return num_actions, dtype, loc, scale, rho


@SETTINGS
@given(posteriors(), alphas, st.booleans())
@example((3, torch.float32, [1e4, -1e4, 0.0], [1e-6, 1e4, 1.0], 1.0), 100.0, True)
@example((2, torch.float32, [5.0, 5.0], [1e-6, 1e-6], 1.0), 100.0, True)
@example((4, torch.float64, [0.0, 1e-3, -1e4, 1e4], [1e4, 1e4, 1e4, 1e4], 1.0), 100.0, False)
def test_meanfield_log_prob_finite_with_finite_gradients(post, alpha, equicorrelated):
    num_actions, dtype, loc_l, scale_l, rho = post
    loc = torch.tensor(loc_l, dtype=dtype, requires_grad=True)
    scale = torch.tensor(scale_l, dtype=dtype, requires_grad=True)
    if equicorrelated:
        # every off-diagonal correlation = rho (rho = 1: identical embeddings)
        corr = torch.full((num_actions, num_actions), rho, dtype=dtype)
        corr.fill_diagonal_(1.0)
    else:
        corr = torch.eye(num_actions, dtype=dtype)
        if num_actions > 1:
            corr[0, 1] = corr[1, 0] = rho
    corr.requires_grad_()
    out = meanfield_log_prob(loc, scale, corr, alpha)
    assert _finite(out)
    assert (out <= 0).all()  # log-probabilities: the a' = a term alone gives p ≤ 1
    (out * torch.linspace(0.5, 1.5, num_actions, dtype=dtype)).sum().backward()
    assert _finite(loc.grad, scale.grad, corr.grad)


@SETTINGS
@given(
    st.integers(min_value=2, max_value=4),
    st.floats(min_value=-1e3, max_value=1e3),
    log_scales,
    alphas,
    st.booleans(),
)
def test_meanfield_log_prob_identical_embeddings_through_kernel(num_actions, loc0, log_scale, alpha, learnable):
    """Embeddings that coincide exactly give k = 1 through the RBF kernel; gradients to the
    embeddings, scales and lengthscale stay finite."""
    emb = torch.zeros(num_actions, 3, requires_grad=True)
    kernel = RBFKernel(lengthscale=0.1, learnable=learnable)
    corr = kernel(emb, emb)
    assert torch.equal(corr, torch.ones_like(corr))
    loc = torch.full((num_actions,), loc0, requires_grad=True)
    scale = torch.full((num_actions,), math.exp(log_scale), requires_grad=True)
    out = meanfield_log_prob(loc, scale, corr, alpha)
    assert _finite(out)
    out[0].backward()
    assert _finite(emb.grad, loc.grad, scale.grad)
    if learnable:
        assert _finite(kernel.log_lengthscale.grad)


@SETTINGS
@given(
    locs, log_scales, locs, log_scales, corrs, gammas,
    st.booleans(), st.booleans(), dtypes,
)
@example(1.0, 0.0, 2.0, 0.0, 1.0, 0.5, False, True, torch.float32)  # k = 1, σ = γσ': Var R = 0
@example(1.0, math.log(1e-6), 2.0, math.log(1e-6), 1.0, 0.99, False, False, torch.float32)  # σ → 0
@example(-1e4, math.log(1e4), 1e4, math.log(1e4), -1.0, 0.999, False, False, torch.float32)
def test_reward_moments_finite_with_finite_gradients(
    q_loc, q_log_scale, n_loc, n_log_scale, k, gamma, terminated, tie_scales, dtype
):
    if tie_scales:  # σ = γσ' (with k = 1 the reward variance is exactly 0)
        n_log_scale = q_log_scale - math.log(gamma) if gamma > 0 else n_log_scale
    t = lambda x: torch.tensor([x], dtype=dtype, requires_grad=True)  # noqa: E731
    args = [t(q_loc), t(math.exp(q_log_scale)), t(n_loc), t(math.exp(n_log_scale)), t(k)]
    r_loc, r_scale = reward_moments(*args, gamma, torch.tensor([terminated]))
    assert _finite(r_loc, r_scale)
    assert (r_scale > 0).all()
    (r_loc + r_scale).sum().backward()
    assert _finite(*[a.grad for a in args])


@SETTINGS
@given(gammas, st.sampled_from([0.0, 1e-12, 1e-6]), dtypes)
def test_reward_moments_degenerate_limits(gamma, tiny, dtype):
    """σ → 0 and k → 1 together: finite, floored scale, finite gradients."""
    q_scale = torch.tensor([tiny], dtype=dtype, requires_grad=True)
    n_scale = torch.tensor([tiny], dtype=dtype, requires_grad=True)
    k = torch.tensor([1.0], dtype=dtype, requires_grad=True)
    loc = torch.tensor([0.5], dtype=dtype, requires_grad=True)
    r_loc, r_scale = reward_moments(loc, q_scale, loc, n_scale, k, gamma, torch.tensor([False]))
    assert _finite(r_loc, r_scale) and (r_scale > 0).all()
    r_scale.sum().backward()
    assert _finite(q_scale.grad, n_scale.grad, k.grad)


@SETTINGS
@given(locs, log_scales, st.floats(min_value=-1e3, max_value=1e3), st.floats(min_value=math.log(1e-3), max_value=math.log(1e3)), dtypes)
def test_gaussian_kl_finite_nonnegative_with_finite_gradients(loc, log_scale, p_loc, p_log_scale, dtype):
    loc_t = torch.tensor([loc], dtype=dtype, requires_grad=True)
    scale_t = torch.tensor([math.exp(log_scale)], dtype=dtype, requires_grad=True)
    kl = gaussian_kl(loc_t, scale_t, p_loc, math.exp(p_log_scale))
    assert _finite(kl)
    assert (kl >= -1e-5 * kl.abs().clamp_min(1.0)).all()
    kl.sum().backward()
    assert _finite(loc_t.grad, scale_t.grad)


def test_functional_api_refuses_bad_scales_and_correlations():
    """Negative scales, correlations outside [-1, 1] and NaNs get a clear error naming the argument."""
    import pytest

    from torchrl_qvirl import functional as F

    loc, scale, corr = torch.zeros(1, 3), torch.ones(1, 3), torch.eye(3)[None]
    bad_scale = torch.tensor([[1.0, -0.5, 1.0]])
    with pytest.raises(ValueError, match="scale must be a non-negative standard deviation; got values such as \\[-0.5\\]"):
        F.meanfield_log_prob(loc, bad_scale, corr)
    with pytest.raises(ValueError, match="corr must be correlations in \\[-1, 1\\]"):
        F.meanfield_log_prob(loc, scale, corr * 1.5)
    with pytest.raises(ValueError, match="corr_row must be correlations"):
        F.meanfield_log_prob_at(loc, scale, torch.tensor([[1.0, float("nan"), 0.0]]), torch.tensor([0]))
    t = torch.zeros(2, dtype=torch.bool)
    with pytest.raises(ValueError, match="next_q_scale must be"):
        F.reward_moments(torch.zeros(2), torch.ones(2), torch.zeros(2), -torch.ones(2), torch.zeros(2), 0.9, t)
    with pytest.raises(ValueError, match="cross_corr must be"):
        F.reward_moments(torch.zeros(2), torch.ones(2), torch.zeros(2), torch.ones(2), torch.full((2,), -2.0), 0.9, t)
    with pytest.raises(ValueError, match="prior_scale must be"):
        F.gaussian_kl(torch.zeros(2), torch.ones(2), 0.0, -1.0)
    # under vmap the values are not inspected (no data-dependent control flow), so a vmapped call runs
    out = torch.vmap(lambda s: F.meanfield_log_prob(loc[0], s, corr[0]))(torch.ones(4, 3))
    assert out.shape == (4, 3)


def test_huge_scales_give_finite_values_not_nan():
    """σ = 1e20 (σ² overflows float32): Eq. 9 and Lemma 1 stay finite or +inf, never NaN."""
    from torchrl_qvirl import functional as F

    loc = torch.tensor([[0.0, 1.0, 2.0]])
    scale = torch.tensor([[1e20, 1.0, 1.0]])
    corr = torch.eye(3)[None]
    logp = F.meanfield_log_prob(loc, scale, corr)
    assert torch.isfinite(logp).all(), logp
    at = F.meanfield_log_prob_at(loc, scale, corr[:, 0], torch.tensor([0]))
    torch.testing.assert_close(at, logp[:, 0])
    huge = torch.full((2,), 1e20)
    r_loc, r_scale = F.reward_moments(torch.zeros(2), huge, torch.zeros(2), huge, torch.ones(2), 0.99,
                                      torch.zeros(2, dtype=torch.bool))
    assert torch.isfinite(r_loc).all() and not torch.isnan(r_scale).any() and (r_scale > 0).all()


def test_nan_guard_keeps_the_plain_gradient_where_the_kernel_rounds_to_one():
    """Nearly equal embeddings give k == 1.0 exactly in float32 while their gradient is not 0: the guard
    against inf·0 must not drop it (it did once, and changed the Safety runs' training)."""
    from torchrl_qvirl import RBFKernel
    from torchrl_qvirl import functional as F

    emb = torch.tensor([[[0.3, -0.2], [0.3 + 1e-5, -0.2], [1.0, 0.5]]], requires_grad=True)
    loc, scale = torch.tensor([[0.1, 0.4, -0.3]]), torch.tensor([[0.5, 0.8, 1.2]], requires_grad=True)
    kernel = RBFKernel()

    def plain(corr_row):  # Eq. 9 at index 0 without any guard
        s_a = scale[..., :1]
        var = (s_a - scale).pow(2) + 2.0 * s_a * scale * (1.0 - corr_row).clamp_min(0.0)
        denom = torch.sqrt(1.0 + F.PROBIT_CONSTANT * var)
        return -torch.logsumexp(-(loc[..., :1] - loc) / denom, dim=-1)

    corr = kernel(emb[:, :1], emb).squeeze(-2)
    assert corr[0, 1].item() == 1.0  # rounds to exactly one
    got = torch.autograd.grad(F.meanfield_log_prob_at(loc, scale, corr, torch.tensor([0])).sum(), (emb, scale))
    corr = kernel(emb[:, :1], emb).squeeze(-2)
    want = torch.autograd.grad(plain(corr).sum(), (emb, scale))
    for g, w in zip(got, want):
        assert torch.equal(g, w)
    assert got[0][0, 1].abs().sum() > 0  # the gradient that a `where` on k = 1 would drop
