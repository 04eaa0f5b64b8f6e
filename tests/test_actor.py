"""Apprentice policies (Sec. 3.5, Eq. 11): risk coefficients, discrete and continuous actors,
and use inside TorchRL rollouts and collectors."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, OneHot

from torchrl_qvirl import QVIRLActor, QVIRLEncoder, RiskAverseSelector, risk_coefficient

# −Φ⁻¹(0.1) and φ(Φ⁻¹(0.1)) / 0.1 (closed forms, computed independently of the library)
KAPPA_QUANTILE_01 = 1.2815515655446004
KAPPA_CVAR_01 = 1.7549833193248685


# ------------------------------------------------------------------ risk coefficients
def test_risk_coefficient_closed_forms():
    assert risk_coefficient("mean") == 0.0
    assert risk_coefficient("lcb", kappa=2.0) == 2.0
    assert risk_coefficient("quantile", quantile=0.1) == pytest.approx(KAPPA_QUANTILE_01, abs=1e-12)
    assert risk_coefficient("cvar", quantile=0.1) == pytest.approx(KAPPA_CVAR_01, abs=1e-12)
    assert risk_coefficient("quantile") == pytest.approx(KAPPA_QUANTILE_01, abs=1e-12)  # q defaults to 0.1
    assert risk_coefficient("quantile", quantile=0.5) == pytest.approx(0.0, abs=1e-12)
    assert risk_coefficient("quantile", quantile=0.975) == pytest.approx(-1.959963984540054, abs=1e-10)
    assert risk_coefficient("cvar", quantile=0.5) == pytest.approx(math.sqrt(2 / math.pi), abs=1e-12)


@pytest.mark.parametrize("q", [0.05, 0.1, 0.3])
def test_risk_coefficients_match_their_definitions(q):
    """q-quantile of N(μ, σ²) = μ - κ_quantile σ; lower-tail CVaR_q = E[X | X ≤ quantile] = μ - κ_cvar σ
    (checked by quadrature of the standard normal density)."""
    normal = torch.distributions.Normal(torch.tensor(0.0, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
    z_q = normal.icdf(torch.tensor(q, dtype=torch.float64))
    assert -risk_coefficient("quantile", quantile=q) == pytest.approx(z_q.item(), abs=1e-10)
    x = torch.linspace(-12.0, z_q.item(), 200_001, dtype=torch.float64)
    density = torch.exp(-0.5 * x**2) / math.sqrt(2 * math.pi)
    tail_mass = torch.trapezoid(density, x)
    tail_mean = torch.trapezoid(x * density, x) / tail_mass
    assert tail_mass.item() == pytest.approx(q, rel=1e-6)
    assert -risk_coefficient("cvar", quantile=q) == pytest.approx(tail_mean.item(), rel=1e-6)


def test_risk_coefficient_errors():
    with pytest.raises(ValueError, match="kappa"):
        risk_coefficient("lcb")
    for q in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValueError, match="quantile"):
            risk_coefficient("quantile", quantile=q)
        with pytest.raises(ValueError, match="quantile"):
            risk_coefficient("cvar", quantile=q)
    with pytest.raises(ValueError, match="mode"):
        risk_coefficient("max")


# ------------------------------------------------------------------ discrete actor
class FixedPosterior(nn.Module):
    """Hand-built discrete encoder: the same (μ_Q, σ_Q) in every state."""

    def __init__(self, loc, scale, embedding_dim=2):
        super().__init__()
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.num_actions = self.loc.shape[-1]
        self.embedding_dim = embedding_dim

    def forward(self, observation):
        batch = observation.shape[:-1]
        a = self.num_actions
        emb = torch.zeros(*batch, a, self.embedding_dim)
        return self.loc.expand(*batch, a), self.scale.expand(*batch, a), emb


# μ - κσ: action 0 wins for κ < 0.6, action 1 on (0.6, 1.5), action 2 on (1.5, 1.9), action 3 beyond.
RISK_LOC = [10.0, 9.4, 7.9, 6.0]
RISK_SCALE = [4.0, 3.0, 2.0, 1.0]


def fixed_encoder():
    return QVIRLEncoder(FixedPosterior(RISK_LOC, RISK_SCALE))


@pytest.mark.parametrize(
    "mode, kwargs, kappa, expected",
    [
        ("mean", {}, 0.0, 0),
        ("quantile", {"quantile": 0.1}, KAPPA_QUANTILE_01, 1),
        ("cvar", {"quantile": 0.1}, KAPPA_CVAR_01, 2),
        ("lcb", {"kappa": 2.0}, 2.0, 3),
    ],
)
def test_risk_modes_pick_different_actions(mode, kwargs, kappa, expected):
    actor = QVIRLActor(fixed_encoder(), mode=mode, **kwargs)
    assert actor.kappa == pytest.approx(kappa, abs=1e-12)
    td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    assert td["action"].shape == (5,)
    assert td["action"].dtype == torch.long
    assert (td["action"] == expected).all()
    loc, scale = torch.tensor(RISK_LOC), torch.tensor(RISK_SCALE)
    torch.testing.assert_close(td["action_score"], (loc - kappa * scale).expand(5, 4))
    torch.testing.assert_close(td["chosen_q_loc"], torch.full((5, 1), RISK_LOC[expected]))
    torch.testing.assert_close(td["chosen_q_scale"], torch.full((5, 1), RISK_SCALE[expected]))


def test_one_hot_and_categorical_outputs_and_specs():
    obs = TensorDict(observation=torch.randn(6, 3), batch_size=[6])
    cat_actor = QVIRLActor(fixed_encoder(), mode="quantile", spec=Categorical(4))
    oh_spec = OneHot(4, dtype=torch.int64)
    oh_actor = QVIRLActor(fixed_encoder(), mode="quantile", spec=oh_spec)
    cat = cat_actor(obs.clone())["action"]
    oh = oh_actor(obs.clone())["action"]
    assert cat.shape == (6,) and oh.shape == (6, 4)
    assert torch.equal(oh, torch.nn.functional.one_hot(cat, 4))
    assert (cat == 1).all()
    assert cat_actor.spec["action"] == Categorical(4)
    assert oh_actor.spec["action"] == oh_spec
    assert Categorical(4, shape=(6,)).is_in(cat)
    assert OneHot(4, shape=(6, 4), dtype=torch.int64).is_in(oh)
    # action_space without spec; a Composite spec is indexed by the action key
    plain = QVIRLActor(fixed_encoder(), action_space="one_hot")(obs.clone())["action"]
    assert torch.equal(plain, torch.nn.functional.one_hot(torch.zeros(6, dtype=torch.long), 4))
    comp = QVIRLActor(fixed_encoder(), spec=Composite(action=OneHot(4, dtype=torch.int64)))
    assert comp(obs.clone())["action"].shape == (6, 4)


def test_discrete_actor_errors():
    with pytest.raises(ValueError, match="contradicts"):
        QVIRLActor(fixed_encoder(), spec=Categorical(4), action_space="one_hot")
    with pytest.raises(ValueError, match="Categorical or OneHot"):
        QVIRLActor(fixed_encoder(), spec=Bounded(-1.0, 1.0, shape=(4,)))
    with pytest.raises(ValueError, match="action_space"):
        RiskAverseSelector(0.0, action_space="multi")
    with pytest.raises(ValueError, match="kappa"):
        QVIRLActor(fixed_encoder(), mode="lcb")


def test_selector_custom_keys():
    sel = RiskAverseSelector(1.0, q_loc_key="m", q_scale_key="s", action_key="act")
    td = TensorDict(m=torch.tensor([[1.0, 0.5]]), s=torch.tensor([[1.0, 0.1]]), batch_size=[1])
    out = sel(td)
    assert out["act"].item() == 1  # 1 - 1 = 0 < 0.5 - 0.1
    assert sel.in_keys == ["m", "s"] and "act" in sel.out_keys


def test_actor_as_env_rollout_policy():
    from torchrl.envs import GymEnv

    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    torch.manual_seed(0)
    actor = QVIRLActor(QVIRLEncoder.mlp(4, 2), mode="lcb", kappa=1.0, spec=env.action_spec)
    rollout = env.rollout(25, actor, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([25])
    assert rollout["action"].shape == (25, 2)
    assert env.action_spec.expand(25, 2).is_in(rollout["action"])
    assert (rollout["action"].sum(-1) == 1).all()
    # the recorded action is the argmax of the recorded scores
    score = rollout["q_loc"] - 1.0 * rollout["q_scale"]
    assert torch.equal(rollout["action"].argmax(-1), score.argmax(-1))
    env.close()


def test_actor_in_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    torch.manual_seed(0)
    actor = QVIRLActor(QVIRLEncoder.mlp(4, 2), mode="quantile", spec=GymEnv("CartPole-v1").action_spec)
    collector = Collector(
        lambda: GymEnv("CartPole-v1"), actor, frames_per_batch=20, total_frames=40,
        auto_register_policy_transforms=False,  # the policy is stateless: no InitTracker needed
    )
    batches = []
    try:
        for batch in collector:
            batches.append(batch)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.numel() == 20
        assert batch["action"].shape[-1] == 2
        assert (batch["action"].sum(-1) == 1).all()
        assert ("next", "observation") in batch.keys(True)
        score = batch["q_loc"] - actor.kappa * batch["q_scale"]
        assert torch.equal(batch["action"].argmax(-1), score.argmax(-1))


# ------------------------------------------------------------------ continuous actor
class QuadraticPosterior(nn.Module):
    """Hand-built continuous encoder: μ_Q(s, a) = -||a - target||², σ_Q(s, a) = 0.1 + |a_0 + 1|;
    records the candidate actions it scores."""

    def __init__(self, target):
        super().__init__()
        self.register_buffer("target", torch.as_tensor(target, dtype=torch.float32))
        self.num_actions = None
        self.seen = []

    def forward(self, observation, action):
        self.seen.append(action.detach().clone())
        loc = -((action - self.target) ** 2).sum(-1)
        scale = 0.1 + (action[..., 0] + 1.0).abs()
        emb = action.new_zeros(*action.shape[:-1], 2)
        return loc, scale, emb


@pytest.mark.parametrize("batch", [(), (5,)])
@pytest.mark.parametrize("kappa", [0.0, 0.5])
def test_continuous_actor_picks_best_candidate_within_bounds(batch, kappa):
    torch.manual_seed(0)
    target = [0.3, -0.5]
    module = QuadraticPosterior(target)
    encoder = QVIRLEncoder(module, in_keys=["observation", "action"], num_actions=None)
    assert encoder.continuous
    spec = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(2,))
    actor = QVIRLActor(encoder, mode="lcb", kappa=kappa, spec=spec, num_candidates=400)
    td = actor(TensorDict(observation=torch.randn(*batch, 3), batch_size=batch))
    action = td["action"]
    assert action.shape == (*batch, 2)
    assert spec.expand(*batch, 2).is_in(action)
    candidates = module.seen[-1]
    assert candidates.shape == (*batch, 400, 2)
    assert spec.expand(*batch, 400, 2).is_in(candidates)
    loc = -((candidates - torch.tensor(target)) ** 2).sum(-1)
    scale = 0.1 + (candidates[..., 0] + 1.0).abs()
    best = (loc - kappa * scale).argmax(-1)
    expected = candidates.gather(-2, best[..., None, None].expand(*batch, 1, 2)).squeeze(-2)
    torch.testing.assert_close(action, expected, rtol=0, atol=0)
    torch.testing.assert_close(td["chosen_q_loc"], loc.gather(-1, best.unsqueeze(-1)))
    torch.testing.assert_close(td["chosen_q_scale"], scale.gather(-1, best.unsqueeze(-1)))
    # close to the known optimum: a = target for κ = 0; the scale pulls a_0 down for κ = 0.5
    # (argmax of -(a0 - 0.3)² - 0.5(a0 + 1.1) is a0 = 0.05)
    optimum = torch.tensor([0.3 if kappa == 0 else 0.05, -0.5])
    assert (action - optimum).abs().max() < 0.2


def test_continuous_actor_errors():
    encoder = QVIRLEncoder.mlp(3, None, action_dim=2)
    with pytest.raises(ValueError, match="Bounded"):
        QVIRLActor(encoder)
    with pytest.raises(ValueError, match="Bounded"):
        QVIRLActor(encoder, spec=Categorical(4))
    with pytest.raises(ValueError, match="num_candidates"):
        QVIRLActor(encoder, spec=Bounded(-1.0, 1.0, shape=(2,)), num_candidates=0)


def test_continuous_actor_env_rollout():
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    torch.manual_seed(0)
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
    actor = QVIRLActor(encoder, mode="quantile", spec=env.action_spec, num_candidates=32)
    rollout = env.rollout(10, actor)
    assert rollout["action"].shape == (10, 1)
    assert env.action_spec.expand(10, 1).is_in(rollout["action"])
    env.close()


def test_continuous_actor_with_batched_env_spec():
    """A batched env (SerialEnv/ParallelEnv) has an action spec with the env batch dims,
    e.g. Bounded(shape=(num_envs, act)); the candidates must still be [*B, N, act]."""
    torch.manual_seed(0)
    target = [0.3, -0.5]
    module = QuadraticPosterior(target)
    encoder = QVIRLEncoder(module, in_keys=["observation", "action"], num_actions=None)
    spec = Bounded(low=-1.0, high=1.0, shape=(4, 2))  # num_envs = 4
    actor = QVIRLActor(encoder, spec=spec, num_candidates=50)
    td = actor(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))
    assert td["action"].shape == (4, 2)
    assert spec.is_in(td["action"])
    assert module.seen[-1].shape == (4, 50, 2)


def test_continuous_actor_batch_size_equal_to_action_dim():
    """A single-env spec Bounded(shape=(2,)) scoring a batch of 2 observations (e.g. a 2-env
    SerialEnv evaluated with the single env's spec): the batch must not be mistaken for the spec's
    env dims. Bounds that differ between envs cannot give one candidate box."""
    torch.manual_seed(0)
    module = QuadraticPosterior([0.3, -0.5])
    encoder = QVIRLEncoder(module, in_keys=["observation", "action"], num_actions=None)
    spec = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(2,))
    td = QVIRLActor(encoder, spec=spec, num_candidates=50)(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))
    assert td["action"].shape == (2, 2) and module.seen[-1].shape == (2, 50, 2)
    assert spec.expand(2, 50, 2).is_in(module.seen[-1])
    uneven = Bounded(low=torch.tensor([[-1.0, -1.0], [-2.0, -1.0]]), high=torch.ones(2, 2), shape=(2, 2))
    with pytest.raises(ValueError, match="bounds differ"):
        QVIRLActor(encoder, spec=uneven, num_candidates=5)(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))


def test_discrete_actor_in_batched_env_rollout():
    from torchrl.envs import GymEnv, SerialEnv

    torch.manual_seed(0)
    env = SerialEnv(2, lambda: GymEnv("CartPole-v1"))
    try:
        actor = QVIRLActor(QVIRLEncoder.mlp(4, 2), mode="cvar", spec=env.action_spec)
        rollout = env.rollout(5, actor)
        assert rollout["action"].shape == (2, 5, 2)
        assert (rollout["action"].sum(-1) == 1).all()
    finally:
        env.close()


def test_continuous_actor_in_batched_env_rollout():
    from torchrl.envs import GymEnv, SerialEnv

    torch.manual_seed(0)
    env = SerialEnv(2, lambda: GymEnv("Pendulum-v1"))
    try:
        assert env.action_spec.shape == (2, 1)
        encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
        actor = QVIRLActor(encoder, spec=env.action_spec, num_candidates=16)
        rollout = env.rollout(5, actor)
        assert rollout["action"].shape == (2, 5, 1)
        assert (rollout["action"].abs() <= 2.0).all()  # Pendulum torque bounds
    finally:
        env.close()


def test_continuous_actor_proposal_candidates():
    """num_proposals of the candidates sit around a proposal policy's action (the proposal itself
    first), the rest are uniform; the argmax still runs over all of them."""
    torch.manual_seed(0)
    module = QuadraticPosterior([0.9, -1.9])
    encoder = QVIRLEncoder(module, in_keys=["observation", "action"], num_actions=None)
    spec = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(2,))
    fixed = torch.tensor([0.95, -1.95])
    proposal = TensorDictModule(lambda obs: fixed.expand(*obs.shape[:-1], 2), in_keys=["observation"], out_keys=["action"])
    actor = QVIRLActor(encoder, spec=spec, num_candidates=50, proposal=proposal, num_proposals=20, proposal_noise=0.05)
    td = actor(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))
    cand = module.seen[-1]
    assert cand.shape == (4, 50, 2) and spec.expand(4, 50, 2).is_in(cand)
    torch.testing.assert_close(cand[:, 0], fixed.expand(4, 2))
    assert (cand[:, :20] - fixed).abs().max() < 0.4
    assert (cand[:, 20:, 0] < 0).any()  # uniform ones still cover the box
    assert (td["action"] - torch.tensor([0.9, -1.9])).abs().max() < 0.2
    with pytest.raises(ValueError, match="proposal module"):
        QVIRLActor(encoder, spec=spec, num_candidates=50, num_proposals=5)
    with pytest.raises(ValueError, match="num_proposals"):
        QVIRLActor(encoder, spec=spec, num_candidates=10, proposal=proposal, num_proposals=11)
