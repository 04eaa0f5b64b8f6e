"""Lemma 1 (App. A): moments of the reward implied by the Gaussian Q posterior through the
linearised inverse Bellman map R = Q(s, a) - γ Q(s', â'), checked against sampling."""
from __future__ import annotations

import pytest
import torch

from torchrl_qvirl.functional import (
    VARIANCE_EPS,
    greedy_next_index,
    reward_moments,
    tabular_reward_moments,
    transition_reward_covariance,
)

F64 = torch.float64
NUM_SAMPLES = 200_000
Z = 4.0  # standard errors allowed


def _random_corr(n, generator, extra=2):
    w = torch.randn(n, n + extra, generator=generator, dtype=F64)
    c = w @ w.T
    d = c.diagonal().sqrt()
    return c / (d[:, None] * d[None, :])


def _sample_gaussian(loc, cov, num_samples, generator):
    chol = torch.linalg.cholesky(cov)
    z = torch.randn(num_samples, loc.shape[-1], generator=generator, dtype=F64)
    return loc + z @ chol.T


def _check_moments(samples, loc, scale):
    """Sample mean/std of ``samples [N, K]`` against ``loc``/``scale [K]`` within Z standard errors."""
    n = samples.shape[0]
    mean, std = samples.mean(0), samples.std(0)
    se_mean = scale / n**0.5
    se_std = scale / (2 * n) ** 0.5  # Gaussian: Var(s) ≈ σ² / 2n
    assert ((mean - loc).abs() <= Z * se_mean + 1e-12).all(), (mean, loc)
    assert ((std - scale).abs() <= Z * se_std + 1e-12).all(), (std, scale)


# ------------------------------------------------------------------ transition form (Eq. 15)
def test_reward_moments_vs_sampling():
    gen = torch.Generator().manual_seed(0)
    gamma = 0.9
    # (μ, σ, μ', σ', k, terminated): independent, correlated, anti-correlated, σ = γσ' with k near 1,
    # and terminated transitions (R = Q).
    settings = torch.tensor(
        [
            [1.0, 1.0, 0.5, 1.0, 0.0, 0],
            [-2.0, 0.5, 3.0, 2.0, 0.7, 0],
            [0.3, 2.0, -1.0, 1.5, -0.6, 0],
            [0.0, 0.9, 1.0, 1.0, 0.95, 0],
            [1.5, 1.2, 4.0, 3.0, 0.4, 1],
            [0.0, 0.3, -2.0, 0.1, 0.99, 1],
        ],
        dtype=F64,
    )
    q_loc, q_scale, n_loc, n_scale, k = settings[:, :5].unbind(-1)
    terminated = settings[:, 5].bool()
    r_loc, r_scale = reward_moments(q_loc, q_scale, n_loc, n_scale, k, gamma, terminated)
    assert r_loc.shape == r_scale.shape == (6,)
    for i in range(settings.shape[0]):
        cov = torch.tensor(
            [[q_scale[i] ** 2, k[i] * q_scale[i] * n_scale[i]], [k[i] * q_scale[i] * n_scale[i], n_scale[i] ** 2]],
            dtype=F64,
        )
        q = _sample_gaussian(torch.stack([q_loc[i], n_loc[i]]), cov, NUM_SAMPLES, gen)
        r = q[:, 0] if terminated[i] else q[:, 0] - gamma * q[:, 1]
        _check_moments(r[:, None], r_loc[i : i + 1], r_scale[i : i + 1])
    # terminated rows: exactly the Q moments
    torch.testing.assert_close(r_loc[terminated], q_loc[terminated], rtol=0, atol=0)
    torch.testing.assert_close(r_scale[terminated], q_scale[terminated], rtol=1e-12, atol=0)


def test_reward_moments_closed_form():
    """μ_R = μ - cμ', σ_R² = σ² - 2cσσ'k + c²σ'² (A Σ Aᵀ with A = [1, -c])."""
    gen = torch.Generator().manual_seed(1)
    n = 64
    q_loc, n_loc = torch.randn(n, generator=gen, dtype=F64), torch.randn(n, generator=gen, dtype=F64)
    q_scale = torch.rand(n, generator=gen, dtype=F64) * 3 + 0.05
    n_scale = torch.rand(n, generator=gen, dtype=F64) * 3 + 0.05
    k = torch.rand(n, generator=gen, dtype=F64) * 2 - 1
    term = torch.rand(n, generator=gen) < 0.3
    gamma = 0.97
    c = gamma * (~term).to(F64)
    r_loc, r_scale = reward_moments(q_loc, q_scale, n_loc, n_scale, k, gamma, term)
    torch.testing.assert_close(r_loc, q_loc - c * n_loc)
    torch.testing.assert_close(r_scale**2, q_scale**2 - 2 * c * q_scale * n_scale * k + c**2 * n_scale**2)


def test_reward_moments_degenerate_variance_is_floored():
    """k = 1 and σ = γσ': R is deterministic; the variance is floored at VARIANCE_EPS, not 0."""
    gamma = 0.5
    r_loc, r_scale = reward_moments(
        torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([2.0]),
        torch.tensor([1.0]), gamma, torch.tensor([False]),
    )
    assert r_loc.item() == 0.0
    assert r_scale.item() == pytest.approx(VARIANCE_EPS**0.5)


def test_reward_moments_terminated_shape_mismatch():
    x = torch.ones(4)
    with pytest.raises(ValueError, match="terminated"):
        reward_moments(x, x, x, x, x * 0, 0.9, torch.zeros(4, 1, dtype=torch.bool))


# ------------------------------------------------------------------ batch covariance
def test_transition_reward_covariance_vs_sampling():
    gen = torch.Generator().manual_seed(2)
    batch, gamma = 4, 0.9
    q_scale = torch.rand(batch, generator=gen, dtype=F64) * 1.5 + 0.3
    n_scale = torch.rand(batch, generator=gen, dtype=F64) * 1.5 + 0.3
    joint_corr = _random_corr(2 * batch, gen)
    terminated = torch.tensor([False, True, False, False])
    cov_r = transition_reward_covariance(q_scale, n_scale, joint_corr, gamma, terminated)
    assert cov_r.shape == (batch, batch)
    torch.testing.assert_close(cov_r, cov_r.T)

    scale = torch.cat([q_scale, n_scale])
    cov_q = scale[:, None] * scale[None, :] * joint_corr
    loc = torch.randn(2 * batch, generator=gen, dtype=F64)
    q = _sample_gaussian(loc, cov_q, NUM_SAMPLES, gen)
    c = gamma * (~terminated).to(F64)
    r = q[:, :batch] - c * q[:, batch:]
    sample_cov = torch.cov(r.T)
    # standard error of a sample covariance entry: sqrt((Σ_ii Σ_jj + Σ_ij²) / N)
    d = cov_r.diagonal()
    se = ((d[:, None] * d[None, :] + cov_r**2) / NUM_SAMPLES).sqrt()
    assert ((sample_cov - cov_r).abs() <= Z * se).all(), (sample_cov, cov_r)

    # its diagonal is the transition-form variance of reward_moments with k = K[i, B + i]
    cross = joint_corr[torch.arange(batch), batch + torch.arange(batch)]
    _, r_scale = reward_moments(loc[:batch], q_scale, loc[batch:], n_scale, cross, gamma, terminated)
    torch.testing.assert_close(cov_r.diagonal(), r_scale**2, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------ known dynamics (Eq. 6-8)
@pytest.fixture
def mdp():
    gen = torch.Generator().manual_seed(3)
    num_states, num_actions = 4, 3
    transition = torch.rand(num_states, num_actions, num_states, generator=gen, dtype=F64) ** 2
    transition = transition / transition.sum(-1, keepdim=True)
    terminal = torch.tensor([False, False, True, False])
    q_loc = torch.randn(num_states, num_actions, generator=gen, dtype=F64) * 2
    q_scale = torch.rand(num_states, num_actions, generator=gen, dtype=F64) + 0.2
    corr = _random_corr(num_states * num_actions, gen, extra=1)
    return dict(q_loc=q_loc, q_scale=q_scale, corr=corr, transition=transition, gamma=0.9, terminal=terminal)


def _sample_tabular_rewards(mdp, num_samples, generator):
    q_loc, q_scale, corr = mdp["q_loc"], mdp["q_scale"], mdp["corr"]
    num_states, num_actions = q_loc.shape
    s_flat = q_scale.reshape(-1)
    cov = s_flat[:, None] * s_flat[None, :] * corr
    q = _sample_gaussian(q_loc.reshape(-1), cov, num_samples, generator).reshape(num_samples, num_states, num_actions)
    greedy = q_loc.argmax(-1)  # â(s') = argmax μ_Q(s', ·), fixed (not per sample)
    v_next = q[:, torch.arange(num_states), greedy]  # [N, S']: Q(s', â(s'))
    cont = mdp["gamma"] * (~mdp["terminal"]).to(F64)  # [S]
    expected_next = torch.einsum("sat,nt->nsa", mdp["transition"], v_next)
    return q - cont[None, :, None] * expected_next  # [N, S, A]


def test_tabular_reward_moments_vs_sampling(mdp):
    gen = torch.Generator().manual_seed(4)
    r_loc, r_scale, r_cov = tabular_reward_moments(
        mdp["q_loc"], mdp["q_scale"], mdp["corr"], mdp["transition"], mdp["gamma"], mdp["terminal"], return_cov=True
    )
    num_states, num_actions = mdp["q_loc"].shape
    n = num_states * num_actions
    assert r_loc.shape == r_scale.shape == (num_states, num_actions)
    assert r_cov.shape == (n, n)
    r = _sample_tabular_rewards(mdp, NUM_SAMPLES, gen)
    _check_moments(r.reshape(NUM_SAMPLES, n), r_loc.reshape(n), r_scale.reshape(n))
    sample_cov = torch.cov(r.reshape(NUM_SAMPLES, n).T)
    d = r_cov.diagonal()
    se = ((d[:, None] * d[None, :] + r_cov**2) / NUM_SAMPLES).sqrt()
    assert ((sample_cov - r_cov).abs() <= Z * se).all()
    torch.testing.assert_close(r_cov.diagonal(), r_scale.reshape(n) ** 2, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(r_cov, r_cov.T)


def test_tabular_reward_moments_mean_is_eq7(mdp):
    """μ_R(s, a) = μ_Q(s, a) - γ(1 - term(s)) Σ_s' p(s'|s, a) max_a' μ_Q(s', a') (Eq. 7)."""
    r_loc, _ = tabular_reward_moments(
        mdp["q_loc"], mdp["q_scale"], mdp["corr"], mdp["transition"], mdp["gamma"], mdp["terminal"]
    )
    v = mdp["q_loc"].max(-1).values
    cont = mdp["gamma"] * (~mdp["terminal"]).to(F64)
    expected = mdp["q_loc"] - cont[:, None] * torch.einsum("sat,t->sa", mdp["transition"], v)
    torch.testing.assert_close(r_loc, expected)
    # the terminal state's rewards are its Q moments
    s = 2
    torch.testing.assert_close(r_loc[s], mdp["q_loc"][s])


def test_tabular_reward_moments_deterministic_chain_matches_transition_form(mdp):
    """With deterministic transitions, the tabular variance equals the transition form's."""
    q_loc, q_scale, corr = mdp["q_loc"], mdp["q_scale"], mdp["corr"]
    num_states, num_actions = q_loc.shape
    nxt = torch.tensor([[1, 2, 3], [0, 0, 2], [2, 2, 2], [3, 1, 0]])
    transition = torch.nn.functional.one_hot(nxt, num_states).to(F64)
    gamma, terminal = 0.8, mdp["terminal"]
    r_loc, r_scale = tabular_reward_moments(q_loc, q_scale, corr, transition, gamma, terminal)
    greedy = greedy_next_index(q_loc)  # flat index of (s', â(s'))
    assert torch.equal(greedy, torch.arange(num_states) * num_actions + q_loc.argmax(-1))
    flat = torch.arange(num_states * num_actions)
    nxt_flat = greedy[nxt.reshape(-1)]
    term = terminal.repeat_interleave(num_actions)
    t_loc, t_scale = reward_moments(
        q_loc.reshape(-1), q_scale.reshape(-1), q_loc.reshape(-1)[nxt_flat], q_scale.reshape(-1)[nxt_flat],
        corr[flat, nxt_flat], gamma, term,
    )
    torch.testing.assert_close(r_loc.reshape(-1), t_loc)
    torch.testing.assert_close(r_scale.reshape(-1), t_scale)


def test_tabular_reward_moments_shape_errors(mdp):
    args = dict(mdp)
    with pytest.raises(ValueError, match="transition"):
        tabular_reward_moments(**{**args, "transition": args["transition"][:, :, :3]})
    with pytest.raises(ValueError, match="corr"):
        tabular_reward_moments(**{**args, "corr": args["corr"][:11, :11]})
    with pytest.raises(ValueError, match="terminal"):
        tabular_reward_moments(**{**args, "terminal": args["terminal"][:3]})


@pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, float("nan")])
def test_gamma_outside_0_1_is_refused(gamma):
    from torchrl_qvirl.functional import reward_moments

    x = torch.ones(3)
    with pytest.raises(ValueError, match="gamma must be in \\[0, 1\\)"):
        reward_moments(x, x, x, x, 0.5 * x, gamma, torch.zeros(3, dtype=torch.bool))
