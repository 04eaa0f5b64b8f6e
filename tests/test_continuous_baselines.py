"""Continuous-action baselines (AVRIL over (s, a) with uniform contrast actions, App. B.3), the
candidate-argmax apprentice, observation standardisation and the generic training loop."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical

from torchrl_qvirl import ContrastActions, InputStandardizer, QVIRLEncoder
from torchrl_qvirl.modules.baselines import CandidateArgmaxActor, make_continuous_avril_networks, make_continuous_bc_actor
from torchrl_qvirl.objectives import AVRILLoss, add_next_action
from torchrl_qvirl.trainers.online import sum_losses, train_steps

OBS, ACT = 4, 2
SPEC = Bounded(-1.0, 1.0, shape=(ACT,))


def batch(n=12, seed=0, traj=None):
    gen = torch.Generator().manual_seed(seed)
    traj = torch.tensor(traj) if traj is not None else torch.arange(n) // 4
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[-1] = True
    td = TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=torch.rand(n, ACT, generator=gen) * 2 - 1,
        next=TensorDict(observation=torch.randn(n, OBS, generator=gen), terminated=terminated, batch_size=[n]),
        traj_id=traj,
        batch_size=[n],
    )
    return add_next_action(td)


class _QuadraticQ(nn.Module):
    """Q(s, a) = -|a - W s|² with known W: the expert action a* = W s is the unique argmax."""

    def __init__(self, weight):
        super().__init__()
        self.register_buffer("weight", weight)

    def forward(self, observation, action):
        target = observation @ self.weight.T
        while target.ndim < action.ndim:
            target = target.unsqueeze(-2)
        return -(action - target).pow(2).sum(-1, keepdim=True)


class _ConstReward(nn.Module):
    def __init__(self, loc=0.3, log_scale=-0.2):
        super().__init__()
        self.loc, self.log_scale = loc, log_scale

    def forward(self, observation):
        shape = (*observation.shape[:-1], 1)
        return torch.full(shape, self.loc), torch.full(shape, self.log_scale)


def known_avril(**contrast):
    weight = torch.randn(ACT, OBS, generator=torch.Generator().manual_seed(3)) * 0.3
    q = TensorDictModule(_QuadraticQ(weight), in_keys=["observation", "action"], out_keys=["action_value"])
    r = TensorDictModule(_ConstReward(), in_keys=["observation"], out_keys=["reward_loc", "reward_log_scale"])
    return AVRILLoss(q, r, contrast=ContrastActions(action_spec=SPEC, **contrast)), weight


def test_continuous_avril_outputs_and_gradients():
    q, r = make_continuous_avril_networks(OBS, ACT, num_cells=(16, 16))
    loss = AVRILLoss(q, r, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=7))
    out = loss(batch())
    for key in ("loss_likelihood", "loss_kl", "loss_td"):
        assert out[key].shape == () and torch.isfinite(out[key])
    sum_losses(out).backward()
    grads = [p.grad for p in loss.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_continuous_avril_td_term_uses_demonstrated_next_action():
    """TD term by hand with the known Q and reward: R sample = Q(s,a) − γ Q(s', a'_demo) (γ = 1)."""
    loss, weight = known_avril(num_contrast_actions=5)
    td = batch(traj=[0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])
    td["next", "terminated"][:] = False
    out = loss(td)
    q = lambda o, a: -(a - o @ weight.T).pow(2).sum(-1)  # noqa: E731
    q_sa = q(td["observation"], td["action"])
    has = td["next", "has_action"].squeeze(-1)
    assert not has.all()  # last rows of trajectories fall back to argmax over candidates
    q_next = q(td["next", "observation"], td["next", "action"])
    sample = q_sa - q_next
    scale = math.exp(-0.2)
    log_q = -0.5 * ((sample - 0.3) / scale) ** 2 - math.log(scale) - 0.5 * math.log(2 * math.pi)
    # rows with a demonstrated next action are exact; the others use a candidate max ≤ the true max 0
    manual_rows = -log_q[has]
    total = out["loss_td"] * td.shape[0]
    assert total >= manual_rows.sum() - 1e-4
    kl = math.log(1 / scale) + (scale**2 + 0.3**2) / 2 - 0.5
    torch.testing.assert_close(out["loss_kl"], torch.tensor(kl), atol=1e-5, rtol=1e-5)


def test_continuous_avril_likelihood_prefers_the_expert_action():
    """With Q maximal at the expert action, its softmax weight beats the uniform contrasts."""
    loss, weight = known_avril(num_contrast_actions=50)
    td = batch(n=64)
    td["action"] = (td["observation"] @ weight.T).clamp(-1, 1)
    out = loss(td)
    assert out["expert_accuracy"] > 0.9
    assert out["loss_likelihood"] < math.log(51)


def test_continuous_avril_rejects_bad_input():
    q, r = make_continuous_avril_networks(OBS, ACT, num_cells=(8,))
    with pytest.raises(TypeError, match="Bounded"):
        AVRILLoss(q, r, contrast=ContrastActions(action_spec=Categorical(3)))
    with pytest.raises(ValueError, match="num_contrast_actions"):
        AVRILLoss(q, r, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=0))
    obs_only = TensorDictModule(nn.Linear(OBS, 1), in_keys=["observation"], out_keys=["action_value"])
    with pytest.raises(ValueError, match="over \\(s, a\\)"):
        AVRILLoss(obs_only, r, contrast=ContrastActions(action_spec=SPEC))
    loss = AVRILLoss(q, r, contrast=ContrastActions(action_spec=SPEC))
    bad = batch()
    bad["action"] = torch.zeros(12, 3)
    with pytest.raises(ValueError, match="continuous action"):
        loss(bad)


def test_candidate_argmax_actor_finds_the_maximiser():
    weight = torch.randn(ACT, OBS, generator=torch.Generator().manual_seed(3)) * 0.3
    q = TensorDictModule(_QuadraticQ(weight), in_keys=["observation", "action"], out_keys=["action_value"])
    actor = CandidateArgmaxActor(q, SPEC, num_candidates=2000)
    obs = torch.randn(5, OBS)
    action = actor(TensorDict(observation=obs, batch_size=[5]))["action"]
    assert action.shape == (5, ACT) and SPEC.is_in(action)
    torch.testing.assert_close(action, (obs @ weight.T).clamp(-1, 1), atol=0.1, rtol=0)


def test_input_standardizer():
    x = torch.randn(500, 3) * torch.tensor([5.0, 0.1, 0.0]) + torch.tensor([1.0, -2.0, 9.81])
    std = InputStandardizer.from_data(x)
    y = std(x)
    torch.testing.assert_close(y.mean(0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(y[:, :2].std(0), torch.ones(2), atol=1e-3, rtol=0)
    assert std.scale[2] == 1.0  # constant entry: centred, not divided by 0
    assert set(std.state_dict()) == {"loc", "scale"}
    with pytest.raises(ValueError, match="last dim 3"):
        std(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="NaN"):
        InputStandardizer.from_data(torch.tensor([[0.0], [float("nan")]]))
    with pytest.raises(ValueError, match="positive"):
        InputStandardizer(torch.zeros(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="obs_dim"):
        QVIRLEncoder.mlp(5, 2, standardizer=std)


def test_standardizer_inside_encoder_and_bc_actor():
    x = torch.randn(100, OBS) * 10 + 3
    std = InputStandardizer.from_data(x)
    enc = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(8,), standardizer=std)
    plain = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(8,))
    plain.module.module.load_state_dict(enc.module.module.state_dict())
    td = TensorDict(observation=x[:6], action=torch.zeros(6, ACT), batch_size=[6])
    a = enc(td.clone())["q_loc"]
    b = plain(TensorDict(observation=std(x[:6]), action=torch.zeros(6, ACT), batch_size=[6]))["q_loc"]
    torch.testing.assert_close(a, b)
    assert "module.standardizer.loc" in enc.state_dict()
    bc = make_continuous_bc_actor(OBS, SPEC, num_cells=(8,), standardizer=std)
    assert SPEC.is_in(bc(TensorDict(observation=x[:6], batch_size=[6]))["action"])


def test_train_steps_reduces_the_loss_and_sum_losses_checks_keys():
    q, r = make_continuous_avril_networks(OBS, ACT, num_cells=(16, 16))
    loss = AVRILLoss(q, r, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=10))
    data = batch(n=32)
    data["action"] = (data["observation"] @ torch.full((OBS, ACT), 0.5)).clamp(-1, 1)
    torch.manual_seed(0)
    stats = train_steps(loss, lambda: data, 300, lr=3e-3, log_every=100, progress=False)
    first, last = stats["history"][0], stats["history"][-1]
    assert [h["iteration"] for h in stats["history"]] == [0, 100, 200, 299]
    assert last["loss_likelihood"] < first["loss_likelihood"] - 0.5
    with pytest.raises(KeyError, match="loss_"):
        sum_losses(TensorDict(accuracy=torch.tensor(1.0)))
    with pytest.raises(ValueError, match="iterations"):
        train_steps(loss, lambda: data, 0)


def test_mean_action_ensemble_averages_its_actors_and_rejects_bad_ones():
    from torchrl_qvirl.modules.baselines import MeanActionEnsemble

    torch.manual_seed(0)
    actors = [make_continuous_bc_actor(OBS, SPEC, num_cells=(8,)) for _ in range(3)]
    obs = torch.randn(5, OBS)
    out = MeanActionEnsemble(actors)(TensorDict(observation=obs, batch_size=[5]))
    by_hand = torch.stack([a(TensorDict(observation=obs, batch_size=[5]))["action"] for a in actors]).mean(0)
    torch.testing.assert_close(out["action"], by_hand)
    assert not torch.allclose(out["action"], actors[0](TensorDict(observation=obs, batch_size=[5]))["action"])
    assert bool((out["action"].abs() <= 1).all())
    with pytest.raises(ValueError, match="at least 2"):
        MeanActionEnsemble(actors[:1])
    with pytest.raises(ValueError, match="different keys"):
        MeanActionEnsemble([actors[0], make_continuous_bc_actor(OBS, SPEC, num_cells=(8,), observation_key="obs")])
