"""Tabular planning (value iteration, policy iteration, implicit gradients) and the NUTS reference."""

from __future__ import annotations

import numpy as np
import pytest
import subprocess
import sys

import torch

from torchrl_qvirl.envs import gridworld_d2
from torchrl_qvirl.planning import boltzmann_log_likelihood, greedy_policy, optimal_q, value_iteration, value_iteration_num_iters
from torchrl_qvirl.reference import combine_chains, compare_to_reference, nuts_reward_posterior, posterior_summary
from pyro.ops.stats import effective_sample_size  # after torchrl_qvirl.reference, which keeps torch's validation default

BELLMAN_ATOL = 1e-5
#: Allowed |NUTS mean - exact mean| in Monte-Carlo standard errors (sd / sqrt(ESS)).
MC_Z = 4.0
NO_DATA_SAMPLES = 300


def _random_mdp(seed: int, num_states: int = 6, num_actions: int = 3, gamma: float = 0.9):
    gen = torch.Generator().manual_seed(seed)
    transition = torch.distributions.Dirichlet(torch.full((num_states,), 0.3)).sample((num_states, num_actions))
    transition = transition.double()
    terminal = torch.zeros(num_states, dtype=torch.bool)
    terminal[0] = True
    reward_s = torch.randn(num_states, generator=gen, dtype=torch.float64) * 10
    reward_sa = torch.randn(num_states, num_actions, generator=gen, dtype=torch.float64) * 10
    return transition, terminal, gamma, reward_s, reward_sa


def _numpy_value_iteration(transition, reward_sa, terminal, gamma, tol=1e-12):
    """Reference: plain Python loops until the sup-norm change is below ``tol``."""
    p, r, t = np.asarray(transition), np.asarray(reward_sa), np.asarray(terminal)
    num_states, num_actions, _ = p.shape
    q = np.zeros((num_states, num_actions))
    while True:
        value = q.max(axis=1)
        new = np.empty_like(q)
        for s in range(num_states):
            for a in range(num_actions):
                new[s, a] = r[s, a] + (0.0 if t[s] else gamma * sum(p[s, a, n] * value[n] for n in range(num_states)))
        if np.abs(new - q).max() < tol:
            return new
        q = new


def _bellman_residual(q, transition, reward_sa, terminal, gamma):
    continuation = gamma * (~terminal).double()[:, None] * torch.einsum("sat,t->sa", transition, q.amax(-1))
    return (q - reward_sa - continuation).abs().max()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_value_iteration_satisfies_bellman_and_matches_numpy(seed):
    transition, terminal, gamma, reward_s, reward_sa = _random_mdp(seed)
    for reward in (reward_s, reward_sa):
        q = value_iteration(transition, reward, terminal, gamma)
        full_reward = reward if reward.ndim == 2 else reward[:, None].expand_as(q)
        assert _bellman_residual(q, transition, full_reward, terminal, gamma) < BELLMAN_ATOL
        np.testing.assert_allclose(
            q.numpy(), _numpy_value_iteration(transition, full_reward, terminal, gamma), atol=BELLMAN_ATOL
        )
        torch.testing.assert_close(q[terminal], full_reward[terminal])  # no continuation at terminals


def test_value_iteration_batched_and_float32():
    transition, terminal, gamma, _, _ = _random_mdp(3)
    rewards = torch.randn(5, transition.shape[0], dtype=torch.float64)
    batched = value_iteration(transition, rewards, terminal, gamma)
    for k in range(5):
        torch.testing.assert_close(batched[k], value_iteration(transition, rewards[k], terminal, gamma))
    q32 = value_iteration(transition.float(), rewards[0].float(), terminal, gamma)
    assert q32.dtype == torch.float32
    torch.testing.assert_close(q32.double(), batched[0], atol=1e-4, rtol=1e-5)
    assert value_iteration_num_iters(0.8) == 90 and value_iteration_num_iters(0.99) > 1000
    with pytest.raises(ValueError, match="reward must be"):
        value_iteration(transition, torch.zeros(2), terminal, gamma)
    # S == A: a 2-D reward is either [K, S] or [S, A]; the caller must say which.
    square = torch.eye(2, dtype=torch.float64)[:, None, :].expand(2, 2, 2)
    reward = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    no_terminal = torch.zeros(2, dtype=torch.bool)
    with pytest.raises(ValueError, match="ambiguous"):
        value_iteration(square, reward, no_terminal, 0.5)
    as_batch = value_iteration(square, reward, no_terminal, 0.5, state_reward=True)
    as_table = value_iteration(square, reward, no_terminal, 0.5, state_reward=False)
    assert as_batch.shape == (2, 2, 2) and as_table.shape == (2, 2)
    torch.testing.assert_close(as_table, reward + 0.5 * as_table.amax(-1)[:, None])  # "stay" dynamics


@pytest.mark.parametrize("seed", [0, 1])
def test_optimal_q_and_implicit_gradients_match_unrolled(seed):
    transition, terminal, gamma, reward_s, reward_sa = _random_mdp(seed)
    states = torch.tensor([1, 2, 3, 4, 5, 1])
    actions = torch.tensor([0, 1, 2, 0, 1, 2])
    for reward in (reward_s, reward_sa, reward_s.repeat(3, 1)):
        q_ref = value_iteration(transition, reward, terminal, gamma, num_iters=400)
        grads = []
        for solve in (
            lambda r: value_iteration(transition, r, terminal, gamma, num_iters=400),
            lambda r: value_iteration(transition, r, terminal, gamma, gradient="implicit"),
            lambda r: optimal_q(transition, r, terminal, gamma),
        ):
            r = reward.clone().requires_grad_()
            q = solve(r)
            torch.testing.assert_close(q.detach(), q_ref, atol=1e-6, rtol=1e-8)
            (grad,) = torch.autograd.grad(boltzmann_log_likelihood(q, states, actions).sum(), r)
            grads.append(grad)
        torch.testing.assert_close(grads[1], grads[0], atol=1e-7, rtol=1e-6)
        torch.testing.assert_close(grads[2], grads[0], atol=1e-7, rtol=1e-6)


def test_optimal_q_gradcheck_and_warm_start():
    transition, terminal, gamma, _, reward_sa = _random_mdp(4, num_states=4, num_actions=2)
    reward = reward_sa.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda r: optimal_q(transition, r, terminal, gamma), (reward,))
    q = optimal_q(transition, reward_sa, terminal, gamma)
    bad_start = (greedy_policy(q) + 1) % q.shape[-1]
    torch.testing.assert_close(optimal_q(transition, reward_sa, terminal, gamma, initial_policy=bad_start), q)


def test_boltzmann_log_likelihood_and_greedy_policy():
    q = torch.tensor([[[1.0, 2.0], [0.0, -1.0]], [[3.0, 3.0], [5.0, 0.0]]], dtype=torch.float64)  # [2, S=2, A=2]
    states, actions = torch.tensor([0, 1, 1]), torch.tensor([1, 0, 1])
    alpha = 0.7
    expected = []
    for qk in q.numpy():
        logits = alpha * qk
        log_pi = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
        expected.append(sum(log_pi[s, a] for s, a in zip(states.tolist(), actions.tolist())))
    torch.testing.assert_close(
        boltzmann_log_likelihood(q, states, actions, alpha), torch.tensor(expected, dtype=torch.float64)
    )
    assert greedy_policy(q).tolist() == [[1, 0], [0, 0]]


def _two_state_problem():
    """State 0: action 0 stays, action 1 moves to the terminal state 1. One demo: (0, move)."""
    transition = torch.zeros(2, 2, 2, dtype=torch.float64)
    transition[0, 0, 0] = transition[0, 1, 1] = 1.0
    transition[1, :, 1] = 1.0
    terminal = torch.tensor([False, True])
    return dict(
        mdp_transition=transition,
        terminal=terminal,
        gamma=0.5,
        states=torch.tensor([0]),
        actions=torch.tensor([1]),
        prior_loc=torch.zeros(2, dtype=torch.float64),
        prior_scale=torch.full((2,), 2.0, dtype=torch.float64),
    )


def _grid_posterior_means(problem, half_width=12.0, points=481):
    """Exact posterior expectations of (Q(0,1) - Q(0,0), R0, R1) by 2-D grid integration."""
    grid = torch.linspace(-half_width, half_width, points, dtype=torch.float64)
    r0, r1 = torch.meshgrid(grid, grid, indexing="ij")
    rewards = torch.stack([r0.flatten(), r1.flatten()], -1)
    q = value_iteration(problem["mdp_transition"], rewards, problem["terminal"], problem["gamma"], state_reward=True)
    log_joint = boltzmann_log_likelihood(q, problem["states"], problem["actions"]) - 0.5 * (
        (rewards / problem["prior_scale"]) ** 2
    ).sum(-1)
    weights = torch.softmax(log_joint, 0)
    q_diff = q[:, 0, 1] - q[:, 0, 0]
    prior_weights = torch.softmax(-0.5 * ((rewards / problem["prior_scale"]) ** 2).sum(-1), 0)
    return (weights @ q_diff, weights @ rewards[:, 0], weights @ rewards[:, 1]), prior_weights @ q_diff


def test_nuts_matches_exact_two_state_posterior():
    problem = _two_state_problem()
    (exact_diff, exact_r0, exact_r1), prior_diff = _grid_posterior_means(problem)
    assert exact_diff - prior_diff > 0.8  # the demonstration is informative, so the check has power
    samples = nuts_reward_posterior(**problem, num_samples=400, warmup_steps=150, seed=0, full_mass=False)
    q = samples["q"]
    for draws, exact in (
        (q[:, 0, 1] - q[:, 0, 0], exact_diff),
        (samples["reward"][:, 0], exact_r0),
        (samples["reward"][:, 1], exact_r1),
    ):
        ess = float(effective_sample_size(draws[None, :, None]))
        standard_error = float(draws.std()) / ess**0.5
        assert abs(float(draws.mean()) - float(exact)) < MC_Z * standard_error, (draws.mean(), exact, standard_error)
    assert samples["divergences"] == 0 and samples["r_hat"].max() < 1.05
    # Sample bookkeeping: value = max_a Q, value_at_mean_greedy at the posterior-mean greedy action.
    torch.testing.assert_close(samples["value"], q.amax(-1))
    assert samples["mean_greedy_action"].tolist() == [1, q.mean(0)[1].argmax().item()]
    torch.testing.assert_close(samples["value_at_mean_greedy"][:, 0], q[:, 0, 1])
    torch.testing.assert_close(samples["value"][:, 1], samples["reward"][:, 1])  # terminal: V = R
    summary = posterior_summary(samples)
    assert len(summary["q_loc"]) == 2 and len(summary["q_loc"][0]) == 2
    assert summary["reward_loc"] == pytest.approx(samples["reward"].mean(0).tolist())


def test_nuts_state_action_without_data_recovers_prior():
    problem = _two_state_problem()
    problem.update(states=torch.zeros(0, dtype=torch.int64), actions=torch.zeros(0, dtype=torch.int64))
    problem["prior_loc"] = torch.tensor([1.0, -3.0], dtype=torch.float64)
    samples = nuts_reward_posterior(
        **problem, reward_parameterization="state_action", num_samples=NO_DATA_SAMPLES, warmup_steps=100, seed=1,
        full_mass=False,
    )
    reward = samples["reward"]
    assert reward.shape == (NO_DATA_SAMPLES, 2, 2) and samples["q"].shape == (NO_DATA_SAMPLES, 2, 2)
    ess = effective_sample_size(reward[None])
    standard_error = 2.0 / ess.sqrt()
    assert ((reward.mean(0) - problem["prior_loc"][:, None]).abs() < MC_Z * standard_error).all()
    assert ((reward.std(0) - 2.0).abs() < 0.25 * 2.0).all()
    summary = posterior_summary(samples)
    assert np.array(summary["reward_sa_loc"]).shape == (2, 2) and np.array(summary["reward_loc"]).shape == (2,)
    # Pooling chains run separately (e.g. in parallel processes).
    pooled = combine_chains([samples, samples])
    assert pooled["reward"].shape == (2 * NO_DATA_SAMPLES, 2, 2) and pooled["settings"]["num_chains"] == 2
    torch.testing.assert_close(pooled["reward"][NO_DATA_SAMPLES:], reward)
    torch.testing.assert_close(pooled["r_hat"], torch.ones(2, 2, dtype=torch.float64), atol=0.05, rtol=0)
    with pytest.raises(ValueError, match="differ in settings"):
        combine_chains([samples, {**samples, "settings": {**samples["settings"], "gamma": 0.9}}])


def test_nuts_rejects_bad_arguments():
    problem = _two_state_problem()
    with pytest.raises(ValueError, match="reward_parameterization"):
        nuts_reward_posterior(**problem, reward_parameterization="action")
    with pytest.raises(ValueError, match="prior_scale must be positive"):
        nuts_reward_posterior(**{**problem, "prior_scale": torch.zeros(2)})
    with pytest.raises(ValueError, match="actions in"):
        nuts_reward_posterior(**{**problem, "actions": torch.tensor([2])})


def test_compare_to_reference():
    experiment = gridworld_d2()
    num_states = experiment.mdp.num_states
    ref = {
        "value_loc": [float(s) for s in range(num_states)],
        "value_scale": [2.0] * num_states,
        "value_at_mean_greedy_loc": [0.0] * num_states,
        "value_at_mean_greedy_scale": [1.0] * num_states,
        "reward_loc": [1.0] * num_states,
        "reward_scale": [4.0] * num_states,
        "q_loc": [[0.0] * 4] * num_states,
        "q_scale": [[1.0] * 4] * num_states,
        "decisions_at_state": {"state": 8, "mean": {"action": "up"}, "mean_minus_2std": {"action": "left"}},
    }
    reference = {"posteriors": {"state": ref}}
    result = {
        "value_loc": [v + 1.0 for v in ref["value_loc"]],
        "value_scale": [4.0] * num_states,
        "reward_loc": ref["reward_loc"],
        "reward_scale": ref["reward_scale"],
        "decisions_at_state": {"state": 8, "mean": {"action": "up"}, "mean_minus_2std": {"action": "up"}},
    }
    out = compare_to_reference(result, reference, "state_action")  # falls back to "state"
    assert out["reference_parameterization"] == "state"
    assert out["value_vs_value"]["standardized_mean_error"] == pytest.approx([0.5] * num_states)
    assert out["value_vs_value"]["scale_ratio"] == pytest.approx([2.0] * num_states)
    assert out["summary"]["reward_vs_reward"]["max_abs_standardized_error"] == 0.0
    assert "q_vs_q" not in out
    assert out["decisions"]["mean"]["match"] and not out["decisions"]["mean_minus_2std"]["match"]
    assert out["summary"]["decisions_match"] is False


def test_importing_the_reference_keeps_torch_distribution_validation_default():
    """pyro's import sets ``Distribution.set_default_validate_args(True)``; TorchRL sets it False and its
    TanhNormal fails the support check when it is True, so importing the NUTS reference must leave it."""
    code = ("import torch; from torchrl.modules import TanhNormal; before = torch.distributions.Distribution._validate_args; "
            "import torchrl_qvirl.reference.mcmc; import torchrl_qvirl; "
            "print(before, torch.distributions.Distribution._validate_args)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"], out



def test_sampling_keeps_torch_distribution_validation_default():
    """pyro's MCMC.run restores pyro's own validation flag (True since its import) on exit, not torch's
    default; sampling must leave TorchRL's ``False`` in place (IQL's TanhNormal actor loss fails otherwise)."""
    from torchrl_qvirl.envs import gridworld_d1

    exp = gridworld_d1()
    mdp = exp.mdp
    before = torch.distributions.Distribution._validate_args
    try:
        for setting in (False, True):
            torch.distributions.Distribution.set_default_validate_args(setting)
            nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions, exp.prior_loc,
                                  exp.prior_scale, num_samples=10, warmup_steps=10, seed=0)
            assert torch.distributions.Distribution._validate_args is setting
    finally:
        torch.distributions.Distribution.set_default_validate_args(before)
