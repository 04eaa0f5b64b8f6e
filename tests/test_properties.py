"""Property tests: finite values and finite gradients on extreme inputs."""
from __future__ import annotations

import math

import pytest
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


# ------------------------------------------------------------------ the functional API's value checks
def _inputs():
    """Valid arguments of every function of the functional API (B = 4 transitions, A = 3 actions,
    a 2-state, 2-action MDP)."""
    gen = torch.Generator().manual_seed(0)
    emb = torch.randn(8, 2, generator=gen)
    joint = RBFKernel()(emb, emb)  # [2B, 2B]
    t = torch.zeros(4, dtype=torch.bool)
    return {
        "meanfield_log_prob": dict(loc=torch.zeros(1, 3), scale=torch.ones(1, 3), corr=torch.eye(3)[None]),
        "meanfield_log_prob_at": dict(loc=torch.zeros(2, 3), scale=torch.ones(2, 3), corr_row=torch.ones(2, 3),
                                      index=torch.tensor([0, 2])),
        "reward_moments": dict(q_loc=torch.zeros(4), q_scale=torch.ones(4), next_q_loc=torch.zeros(4),
                               next_q_scale=torch.ones(4), cross_corr=torch.full((4,), 0.5), gamma=0.9, terminated=t),
        "transition_reward_covariance": dict(q_scale=torch.ones(4), next_q_scale=torch.ones(4), joint_corr=joint,
                                             gamma=0.9, terminated=t),
        "tabular_reward_moments": dict(q_loc=torch.zeros(2, 2), q_scale=torch.ones(2, 2), corr=RBFKernel()(emb[:4], emb[:4]),
                                       transition=torch.full((2, 2, 2), 0.5), gamma=0.9,
                                       terminal=torch.tensor([False, True])),
        "gaussian_kl": dict(loc=torch.zeros(4), scale=torch.ones(4), prior_loc=torch.zeros(4), prior_scale=1.0),
        "gaussian_kl_full": dict(loc=torch.zeros(4), cov=torch.eye(4) + 0.5, prior_loc=torch.zeros(4),
                                 prior_cov=torch.eye(4)),
    }


def _call(name, **changes):
    from torchrl_qvirl import functional as F

    return getattr(F, name)(**{**_inputs()[name], **changes})


def _with(x, index, value):
    x = x.clone().float() if not x.is_floating_point() else x.clone()
    x[index] = value
    return x


NON_FINITE_LOCATIONS = [
    ("meanfield_log_prob", "loc"), ("meanfield_log_prob_at", "loc"), ("reward_moments", "q_loc"),
    ("reward_moments", "next_q_loc"), ("tabular_reward_moments", "q_loc"), ("gaussian_kl", "loc"),
    ("gaussian_kl", "prior_loc"), ("gaussian_kl_full", "loc"), ("gaussian_kl_full", "prior_loc"),
]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("name, arg", NON_FINITE_LOCATIONS)
def test_non_finite_locations_are_refused_naming_the_argument(name, arg, value):
    """A NaN or ±inf location raised nowhere (it came out as NaN): now a ValueError naming it."""
    from torchrl_qvirl.functional import NonFiniteValueError

    x = _inputs()[name][arg]
    with pytest.raises(NonFiniteValueError, match=f"^{arg} must be finite \\(no NaN or inf\\); got values such as \\[{value}\\]"):
        _call(name, **{arg: _with(x, (0,) * x.ndim, value)})


@pytest.mark.parametrize("name, arg", [("meanfield_log_prob", "scale"), ("reward_moments", "q_scale"),
                                       ("transition_reward_covariance", "next_q_scale"),
                                       ("tabular_reward_moments", "q_scale"), ("gaussian_kl", "scale")])
def test_infinite_scales_are_refused(name, arg):
    """σ = inf gave NaN ((inf - inf)² in Eq. 9's pair variance, inf · 0 in Σ_Q): refused like a NaN."""
    from torchrl_qvirl.functional import NonFiniteValueError

    x = _inputs()[name][arg]
    with pytest.raises(NonFiniteValueError, match=f"^{arg} must be a non-negative standard deviation; got values such as \\[inf\\]"):
        _call(name, **{arg: _with(x, (0,) * x.ndim, float("inf"))})
    with pytest.raises(ValueError, match=f"^{arg} must be a non-negative standard deviation") as err:
        _call(name, **{arg: _with(x, (0,) * x.ndim, -1.0)})
    assert type(err.value) is ValueError  # a negative scale is a wrong input, not an overflow


def test_prior_scale_must_be_positive():
    with pytest.raises(ValueError, match="prior_scale must be a positive standard deviation; got values such as \\[0.0\\]"):
        _call("gaussian_kl", prior_scale=0.0)


def test_alpha_beyond_alpha_max_is_refused_and_alpha_max_is_finite_on_extreme_inputs():
    """α = 1e20 gave NaN (α² overflows float32; inf · 0 on the diagonal a' = a): refused with the range;
    at α = ALPHA_MAX the most extreme finite inputs give no NaN and no +inf."""
    from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
    from torchrl_qvirl import functional as F

    for alpha in (1e20, torch.tensor(1e20), float("nan"), torch.tensor(float("nan")), 2 * F.ALPHA_MAX):
        with pytest.raises(ValueError, match="alpha must be positive and at most ALPHA_MAX = 10000"):
            _call("meanfield_log_prob", alpha=alpha)
        with pytest.raises(ValueError, match="alpha must be positive and at most ALPHA_MAX"):
            _call("meanfield_log_prob_at", alpha=alpha)
    with pytest.raises(ValueError, match="alpha must be at most ALPHA_MAX"):
        QVIRLLoss(QVIRLEncoder.mlp(2, 2, num_cells=(4,)), alpha=1e20)
    big = torch.finfo(torch.float32).max / 2
    for dtype in (torch.float32, torch.float64):
        for loc in ([0.0, 1.0, 2.0], [big, -big, 0.0]):
            for scale in ([1e20, 1.0, 0.0], [0.0, 0.0, 0.0], [big, big, 1.0]):
                for corr in (torch.eye(3), torch.ones(3, 3)):
                    args = (torch.tensor([loc], dtype=dtype), torch.tensor([scale], dtype=dtype), corr[None].to(dtype))
                    out = F.meanfield_log_prob(*args, F.ALPHA_MAX)
                    assert not torch.isnan(out).any() and (out < float("inf")).all(), (loc, scale, corr, out)


def test_covariances_have_the_variance_bounds_of_reward_moments():
    """σ = 1e20 (σσ' overflows float32): transition_reward_covariance and tabular_reward_moments gave
    NaN/inf; now they share reward_moments' bounds [VARIANCE_EPS, VARIANCE_MAX] (and diag(r_cov) = σ_R²)."""
    from torchrl_qvirl import functional as F
    from torchrl_qvirl.functional.checks import VARIANCE_MAX

    huge = torch.full((4,), 1e20)
    kw = _inputs()["transition_reward_covariance"]
    cov = F.transition_reward_covariance(huge, huge, kw["joint_corr"], 0.9, kw["terminated"])
    assert torch.isfinite(cov).all(), cov
    assert (cov.abs() <= VARIANCE_MAX).all() and (cov.diagonal() >= F.VARIANCE_EPS).all()
    tab = _inputs()["tabular_reward_moments"]
    r_loc, r_scale, r_cov = F.tabular_reward_moments(tab["q_loc"], torch.full((2, 2), 1e20), tab["corr"],
                                                     tab["transition"], 0.9, tab["terminal"], return_cov=True)
    assert torch.isfinite(r_cov).all() and torch.isfinite(r_scale).all(), (r_scale, r_cov)
    assert (r_cov.abs() <= VARIANCE_MAX).all()
    torch.testing.assert_close(r_cov.diagonal(), r_scale.reshape(-1).pow(2))
    # the floor: Var R = 0 exactly (k = 1, σ = γσ') is VARIANCE_EPS in the covariance as in reward_moments
    ones = torch.ones(2, 2)
    _, r_scale, r_cov = F.tabular_reward_moments(tab["q_loc"], torch.zeros(2, 2), torch.ones(4, 4), tab["transition"],
                                                 0.9, tab["terminal"], return_cov=True)
    torch.testing.assert_close(r_cov.diagonal(), torch.full((4,), F.VARIANCE_EPS))
    torch.testing.assert_close(r_scale, ones * F.VARIANCE_EPS**0.5)


def _asymmetric(x):
    x = x.clone()
    x[..., 0, 1] += 0.3
    return x


@pytest.mark.parametrize("name, changes, match", [
    ("gaussian_kl_full", {"cov": torch.eye(4) + torch.tril(torch.full((4, 4), 0.5))}, "cov must be symmetric"),
    ("gaussian_kl_full", {"prior_cov": torch.eye(4) + torch.triu(torch.full((4, 4), 0.5), 1)}, "prior_cov must be symmetric"),
    ("meanfield_log_prob", {"corr": _asymmetric(torch.eye(3)[None])}, "corr must be symmetric"),
    ("transition_reward_covariance", {"joint_corr": _asymmetric(torch.eye(8))}, "joint_corr must be symmetric"),
    ("tabular_reward_moments", {"corr": _asymmetric(torch.eye(4))}, "corr must be symmetric"),
    ("tabular_reward_moments", {"transition": torch.full((2, 2, 2), 0.45)}, "transition rows must sum to 1; the largest deviation is 0.1"),
    ("tabular_reward_moments", {"transition": torch.tensor([[[1.5, -0.5]] * 2] * 2)}, "transition must be probabilities in \\[0, 1\\]"),
])
def test_malformed_inputs_are_refused(name, changes, match):
    """Non-symmetric covariances/kernels (the Cholesky read the lower triangle only) and transition rows
    not summing to 1 were used as given."""
    with pytest.raises(ValueError, match=match):
        _call(name, **changes)


def test_fractional_indices_and_flags_are_refused_integral_ones_accepted():
    """A fractional index was truncated by ``.long()`` and a fractional termination flag read as True by
    ``.bool()``: now refused; integral float indices and 0/1 float flags equal the long/bool ones, and
    the valid arguments of every function pass every check."""
    for name, changes, match in [
        ("tabular_reward_moments", {"terminal": torch.tensor([0.0, 0.5])}, "terminal must be bool or 0/1 flags; got values such as \\[0.5\\]"),
        ("reward_moments", {"terminated": torch.tensor([0.0, 0.2, 1.0, 0.0])}, "terminated must be bool or 0/1 flags; got values such as \\[0.2"),
        ("transition_reward_covariance", {"terminated": torch.tensor([0.0, 0.0, 0.7, 1.0])}, "terminated must be bool or 0/1 flags"),
        ("reward_moments", {"terminated": torch.tensor([0, 2, 0, 0])}, "terminated must be bool or 0/1 flags; got values such as \\[2\\]"),
        ("meanfield_log_prob_at", {"index": torch.tensor([0.0, 1.5])}, "index must be integer indices; got values such as \\[1.5\\]"),
        ("meanfield_log_prob_at", {"index": torch.tensor([0, 3])}, "index must be indices in \\[0, 3\\); got values such as \\[3\\]"),
        ("meanfield_log_prob_at", {"index": torch.tensor([-1, 0])}, "index must be indices in \\[0, 3\\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            _call(name, **changes)
    for name in _inputs():
        out = _call(name)
        assert all(torch.isfinite(o).all() for o in (out if isinstance(out, tuple) else (out,)))
    torch.testing.assert_close(_call("meanfield_log_prob_at", index=torch.tensor([0.0, 2.0])), _call("meanfield_log_prob_at"))
    flags = torch.tensor([0.0, 1.0, 0.0, 1.0])
    torch.testing.assert_close(_call("reward_moments", terminated=flags), _call("reward_moments", terminated=flags.bool()))


def test_value_checks_can_be_turned_off_like_torch_distributions_validation():
    """set_value_checks(False) skips the value checks (a NaN location comes out as NaN, as before the
    checks) and returns the previous setting; turned back on, the same call raises."""
    from torchrl_qvirl import functional as F

    q_loc = torch.tensor([float("nan"), 0.0, 0.0, 0.0])
    previous = F.set_value_checks(False)
    try:
        r_loc, _ = _call("reward_moments", q_loc=q_loc)
    finally:
        assert F.set_value_checks(previous) is False
    assert previous is True and torch.isnan(r_loc[0])
    with pytest.raises(F.NonFiniteValueError, match="q_loc must be finite"):
        _call("reward_moments", q_loc=q_loc)
