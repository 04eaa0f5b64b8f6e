"""Continuous apprentices as TorchRL policies: make_posterior_policy, PosteriorPolicyLoss (Eq. 11 as
SAC's actor objective) and QVIRLLoss's proposal policy (App. B.3)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.modules.policy import make_posterior_policy
from torchrl_qvirl.objectives.posterior_policy import PosteriorPolicyLoss

from continuous_helpers import KnownPosterior

OBS, ACT = 3, 2
LOW, HIGH = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.0])
SPEC = Bounded(low=LOW, high=HIGH, shape=(ACT,))


_Known = KnownPosterior


def known_encoder():
    return QVIRLEncoder(_Known(), in_keys=("observation", "action"), num_actions=None)


def states(n=16, seed=0):
    return TensorDict(observation=torch.randn(n, OBS, generator=torch.Generator().manual_seed(seed)), batch_size=[n])


def test_policy_modes_deterministic_vs_random():
    torch.manual_seed(0)
    policy = make_posterior_policy(OBS, SPEC, num_cells=(16,))
    td = states(64)
    torch.manual_seed(1)
    a = policy(td.clone())["action"]
    torch.manual_seed(2)
    b = policy(td.clone())["action"]
    torch.testing.assert_close(a, b)  # default (deterministic) mode ignores the global RNG
    loc = policy.get_dist(td.clone()).deterministic_sample
    torch.testing.assert_close(a, loc)
    with set_exploration_type(ExplorationType.RANDOM):
        c, d = policy(td.clone())["action"], policy(td.clone())["action"]
    assert not torch.allclose(c, d)
    for x in (a, c):
        assert SPEC.is_in(x)


def test_actor_loss_matches_a_hand_computation():
    """loss_actor = mean[β log π(a|s) − (μ_Q − κσ_Q)] at a = rsample, with the TanhNormal density
    written out: log N(u; m, s) − Σ log(1 − tanh²u) − Σ log((high − low)/2), a = low + (high−low)(tanh u + 1)/2."""
    torch.manual_seed(0)
    policy = make_posterior_policy(OBS, SPEC, num_cells=(16,))
    kappa, beta = 1.28, 0.3
    loss = PosteriorPolicyLoss(policy, known_encoder(), kappa=kappa, alpha_init=beta)
    td = states(32)
    torch.manual_seed(5)
    out = loss(td)
    params = policy.module[0](td.clone())  # loc, scale before the tanh
    m, s = params["loc"], params["scale"]
    torch.manual_seed(5)
    u = m + s * torch.randn_like(m)  # the same reparameterised draw
    t = torch.tanh(u)
    action = LOW + (HIGH - LOW) * (t + 1) / 2
    log_prob = (torch.distributions.Normal(m, s).log_prob(u) - torch.log1p(-t.pow(2))
                - torch.log((HIGH - LOW) / 2)).sum(-1)
    w = known_encoder().module.weight
    mu = -(action - td["observation"] @ w.T).pow(2).sum(-1)
    sigma = 0.5 + 0.1 * action.norm(dim=-1)
    expected = (beta * log_prob - (mu - kappa * sigma)).mean()
    torch.testing.assert_close(out["loss_actor"], expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["entropy"], -log_prob.mean(), rtol=1e-4, atol=1e-4)
    target = -float(ACT)
    torch.testing.assert_close(out["loss_alpha"], -(math.log(beta) * (log_prob + target)).mean(), rtol=1e-4, atol=1e-4)


def test_actor_loss_trains_the_policy_only_and_finds_the_risk_adjusted_optimum():
    """The posterior is frozen (no gradient reaches it); with κ > 0 the policy's mode moves to the
    optimum of μ − κσ (σ grows with ‖a‖, so towards the origin relative to the κ = 0 optimum)."""
    torch.manual_seed(0)
    encoder = known_encoder()
    results = {}
    for kappa in (0.0, 3.0):
        policy = make_posterior_policy(OBS, SPEC, num_cells=(32, 32))
        loss = PosteriorPolicyLoss(policy, encoder, kappa=kappa, alpha_init=1e-3, fixed_alpha=True)
        opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
        for i in range(250):
            out = loss(states(64, seed=i))
            opt.zero_grad()
            (out["loss_actor"] + out["loss_alpha"]).backward()
            opt.step()
        assert all(p.grad is None for p in encoder.parameters())
        results[kappa] = policy(states(256, seed=10_000))["action"]
    td = states(256, seed=10_000)
    target = (td["observation"] @ encoder.module.weight.T).clamp(LOW, HIGH)
    assert (results[0.0] - target).norm(dim=-1).mean() < 0.15  # the κ = 0 policy finds argmax μ
    assert results[3.0].norm(dim=-1).mean() < results[0.0].norm(dim=-1).mean() - 0.05


def test_actor_loss_reads_expert_and_kl_states():
    policy = make_posterior_policy(OBS, SPEC, num_cells=(8,))
    loss = PosteriorPolicyLoss(policy, known_encoder())
    batch = TensorDict(expert=states(5, 1), kl=states(7, 2), batch_size=[])
    seen = []
    original = loss._states
    loss._states = lambda td: seen.append(original(td)) or seen[-1]
    loss(batch)
    assert seen[0].batch_size == torch.Size([12])
    torch.testing.assert_close(seen[0]["observation"], torch.cat([batch["expert", "observation"], batch["kl", "observation"]]))


def test_actor_loss_errors():
    policy = make_posterior_policy(OBS, SPEC, num_cells=(8,))
    with pytest.raises(ValueError, match="kappa"):
        PosteriorPolicyLoss(policy, known_encoder(), kappa=-1.0)
    with pytest.raises(ValueError, match="continuous-action encoder"):
        PosteriorPolicyLoss(policy, QVIRLEncoder.mlp(OBS, 2))
    with pytest.raises(KeyError, match="observation"):
        PosteriorPolicyLoss(policy, known_encoder())(TensorDict(obs=torch.zeros(3, OBS), batch_size=[3]))


def _transitions(n, seed):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=LOW + (HIGH - LOW) * torch.rand(n, ACT, generator=gen),
        next=TensorDict(observation=torch.randn(n, OBS, generator=gen), terminated=torch.zeros(n, 1, dtype=torch.bool),
                        batch_size=[n]),
        batch_size=[n],
    )


def test_proposal_supplies_the_next_action_and_contrast_samples():
    """With a proposal, the next-state argmax sees the policy's deterministic action (here the
    argmax of μ itself, so μ_Q(s', â') equals μ at the policy's action) and Eq. 9's first
    contrast actions are the policy's samples."""
    torch.manual_seed(0)
    policy = make_posterior_policy(OBS, SPEC, num_cells=(8,))
    encoder = known_encoder()
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=6, proposal=policy,
                                                       num_proposed_contrast=4, num_next_candidates=1))
    data = TensorDict(expert=_transitions(5, 1), kl=_transitions(4, 2), batch_size=[])
    captured = {}
    original = loss._score_groups

    def spy(groups):
        result = original(groups)
        captured.setdefault("calls", []).append([a.detach().clone() for _, a in groups])
        return result

    loss._score_groups = spy
    loss(data)
    (next_only,), (expert_actions, kl_actions, next_action) = captured["calls"]
    greedy = policy.get_dist(data["kl", "next"].select("observation").copy()).deterministic_sample
    torch.testing.assert_close(next_only[:, 0], greedy)  # the only candidate is the policy's action
    torch.testing.assert_close(next_action[:, 0], greedy)
    torch.testing.assert_close(expert_actions[:, 0], data["expert", "action"])
    assert expert_actions.shape == (5, 7, ACT)
    # the 4 proposed contrasts are policy samples: in the box and spread around its mode
    proposed = expert_actions[:, 1:5]
    assert SPEC.is_in(proposed.reshape(-1, ACT))
    assert not torch.allclose(proposed[:, 0], proposed[:, 1])
    assert sum(p.numel() for p in loss.parameters()) == sum(p.numel() for p in encoder.parameters())  # policy not trained here


def test_proposal_errors():
    policy = make_posterior_policy(OBS, SPEC, num_cells=(8,))
    with pytest.raises(ValueError, match="num_proposed_contrast"):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=3, proposal=policy,
                                                            num_proposed_contrast=4))
    with pytest.raises(ValueError, match="needs a proposal"):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_proposed_contrast=2))
    with pytest.raises(TypeError, match="get_dist"):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, proposal=nn.Linear(2, 2)))
    with pytest.raises(ValueError, match="num_next_candidates"):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_next_candidates=0))
