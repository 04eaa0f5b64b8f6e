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
from torchrl.envs.utils import ExplorationType, set_exploration_type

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

    def __init__(self, loc, scale, embedding_dim=2, embedding=None):
        super().__init__()
        self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.num_actions = self.loc.shape[-1]
        if embedding is None:
            embedding = torch.zeros(self.num_actions, embedding_dim)
        self.register_buffer("embedding", torch.as_tensor(embedding, dtype=torch.float32))
        self.embedding_dim = self.embedding.shape[-1]

    def forward(self, observation):
        batch = observation.shape[:-1]
        a = self.num_actions
        emb = self.embedding.expand(*batch, a, self.embedding_dim)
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
        exploration_type=ExplorationType.DETERMINISTIC,  # collectors default to RANDOM (Thompson draws)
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


# ------------------------------------------------------------------ probabilistic discrete actor (Thompson draws)
from torchrl.modules import ProbabilisticActor  # noqa: E402

from torchrl_qvirl import (  # noqa: E402
    THOMPSON_NUGGET,
    ContinuousQVIRLActor,
    DiscreteQVIRLActor,
    OneHotQPosteriorThompson,
    QPosteriorThompson,
    RBFKernel,
)

NON_RANDOM = [ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN]


def _phi(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def spread_encoder(loc, scale):
    """FixedPosterior whose action embeddings are far apart (RBF correlations ≈ 0)."""
    a = len(loc)
    return QVIRLEncoder(FixedPosterior(loc, scale, embedding=10.0 * torch.eye(a, 3)))


def test_nugget_matches_the_loss():
    from torchrl_qvirl.objectives.qvirl import KERNEL_NUGGET

    assert THOMPSON_NUGGET == KERNEL_NUGGET


def test_actor_classes_and_distribution():
    discrete = QVIRLActor(fixed_encoder(), mode="quantile")
    assert isinstance(discrete, DiscreteQVIRLActor) and isinstance(discrete, ProbabilisticActor)
    assert isinstance(discrete, QVIRLActor)
    continuous = QVIRLActor(QVIRLEncoder.mlp(3, None, action_dim=2), spec=Bounded(-1.0, 1.0, shape=(2,)))
    assert isinstance(continuous, ContinuousQVIRLActor) and isinstance(continuous, QVIRLActor)
    assert not isinstance(continuous, ProbabilisticActor)
    td = discrete(TensorDict(observation=torch.randn(3, 3), batch_size=[3]))
    dist = discrete.get_dist(td)
    assert type(dist) is QPosteriorThompson
    assert dist.kappa == pytest.approx(KAPPA_QUANTILE_01) and dist.kernel is discrete.kernel
    one_hot = QVIRLActor(fixed_encoder(), spec=OneHot(4))
    assert type(one_hot.get_dist(one_hot.module[0](td.clone()))) is OneHotQPosteriorThompson
    assert discrete.encoder is discrete.module[0][0] and continuous.encoder is continuous.module[0].encoder
    kernel = RBFKernel(0.5)
    assert QVIRLActor(fixed_encoder(), kernel=kernel).get_dist(td).kernel is kernel
    with pytest.raises(ValueError, match="continuous"):
        QVIRLActor(fixed_encoder(), proposal=nn.Identity(), num_proposals=2)
    with pytest.raises(ValueError, match="discrete encoder"):
        DiscreteQVIRLActor(QVIRLEncoder.mlp(3, None, action_dim=2))
    with pytest.raises(ValueError, match="continuous encoder"):
        ContinuousQVIRLActor(fixed_encoder(), spec=Bounded(-1.0, 1.0, shape=(2,)))


@pytest.mark.parametrize("kappa", [0.0, 1.3, -0.7])
def test_deterministic_sample_is_hand_computed_risk_argmax(kappa):
    g = torch.Generator().manual_seed(0)
    loc, scale = torch.randn(6, 5, generator=g), torch.rand(6, 5, generator=g) * 2
    emb = torch.randn(6, 5, 3, generator=g)
    expected = []
    for b in range(6):  # argmax_a μ_a - κ σ_a, one state at a time in Python floats
        scores = [loc[b, a].item() - kappa * scale[b, a].item() for a in range(5)]
        expected.append(max(range(5), key=lambda a: scores[a]))
    expected = torch.tensor(expected)
    assert len(set(expected.tolist())) > 1  # the states do not all agree
    dist = QPosteriorThompson(loc, scale, emb, kappa=kappa)
    oh = OneHotQPosteriorThompson(loc, scale, emb, kappa=kappa, dtype=torch.bool)
    for value in (dist.deterministic_sample, dist.mode, dist.mean):
        assert value.dtype == torch.long and torch.equal(value, expected)
    for value in (oh.deterministic_sample, oh.mode, oh.mean):
        assert value.dtype == torch.bool and torch.equal(value, torch.nn.functional.one_hot(expected, 5).bool())
    assert dist.batch_shape == (6,) and dist.event_shape == () and oh.event_shape == (5,)


@pytest.mark.parametrize("mode, kwargs", [("mean", {}), ("lcb", {"kappa": 0.7}), ("quantile", {}), ("cvar", {})])
@pytest.mark.parametrize("space", ["categorical", "one_hot"])
def test_deterministic_actor_equals_the_greedy_selector(mode, kwargs, space):
    """Under DETERMINISTIC (and MODE/MEAN, and by default) the probabilistic actor writes exactly
    what the deterministic selector (the actor before it became probabilistic) writes."""
    torch.manual_seed(0)
    encoder = QVIRLEncoder.mlp(4, 5, init_scale=2.0)
    actor = QVIRLActor(encoder, mode=mode, action_space=space, **kwargs)
    selector = RiskAverseSelector(actor.kappa, action_space=space)
    td = TensorDict(observation=3 * torch.randn(256, 4), batch_size=[256])
    reference = selector(encoder(td.clone()))
    assert len(reference["action_score"].argmax(-1).unique()) > 1
    runs = [actor(td.clone())]
    for kind in NON_RANDOM:
        with set_exploration_type(kind):
            runs.append(actor(td.clone()))
    for out in runs:
        for key in ("action", "action_score", "chosen_q_loc", "chosen_q_scale"):
            assert torch.equal(out[key], reference[key]), key


def test_discrete_deterministic_evaluation_ignores_the_global_seed():
    actor = QVIRLActor(spread_encoder([0.0, 0.2, 0.1], [3.0, 3.0, 3.0]), mode="lcb", kappa=0.0)
    td = TensorDict(observation=torch.zeros(64, 3), batch_size=[64])

    def act(seed, kind):
        torch.manual_seed(seed)
        with set_exploration_type(kind):
            return actor(td.clone())["action"]

    for kind in NON_RANDOM:
        assert torch.equal(act(1, kind), act(2, kind))
        assert (act(1, kind) == 1).all()
    torch.manual_seed(1)
    assert (actor(td.clone())["action"] == 1).all()  # no context: default_interaction_type DETERMINISTIC
    # the same comparison under RANDOM does see the seed (so the check above can fail)
    assert not torch.equal(act(1, ExplorationType.RANDOM), act(2, ExplorationType.RANDOM))
    assert torch.equal(act(1, ExplorationType.RANDOM), act(1, ExplorationType.RANDOM))


def test_thompson_two_actions_exact_probability():
    """P(a = 0) = Φ((μ0 - μ1) / sqrt(σ0² + σ1² - 2ρσ0σ1)), ρ = (1 - ν) k(e0, e1); empirical
    frequency of 400k draws within 4 standard errors, and log_prob exact."""
    loc, scale = torch.tensor([0.3, 0.0]), torch.tensor([1.0, 0.5])
    emb = torch.tensor([[0.0, 0.0], [1.0, 0.0]])  # RBF ℓ = 1: k = exp(-1/2)
    rho = (1 - THOMPSON_NUGGET) * math.exp(-0.5)
    p0 = _phi(0.3 / math.sqrt(1.0 + 0.25 - 2 * rho * 1.0 * 0.5))
    p0_uncorrelated = _phi(0.3 / math.sqrt(1.25))
    n = 400_000
    se = math.sqrt(p0 * (1 - p0) / n)
    assert abs(p0 - p0_uncorrelated) > 20 * se  # the correlation matters at this sample size
    dist = QPosteriorThompson(loc, scale, emb)
    torch.manual_seed(0)
    draws = dist.sample((n,))
    assert draws.shape == (n,) and draws.dtype == torch.long
    assert abs((draws == 0).double().mean().item() - p0) < 4 * se
    assert dist.log_prob(torch.tensor(0)).exp().item() == pytest.approx(p0, abs=1e-6)
    assert dist.log_prob(torch.tensor([1, 0])).exp().tolist() == pytest.approx([1 - p0, p0], abs=1e-6)
    oh = OneHotQPosteriorThompson(loc, scale, emb)
    assert oh.log_prob(torch.tensor([0, 1])).exp().item() == pytest.approx(1 - p0, abs=1e-6)
    assert oh.log_prob(torch.tensor([True, False])).exp().item() == pytest.approx(p0, abs=1e-6)
    torch.manual_seed(0)
    oh_draws = oh.sample((n,))
    assert torch.equal(oh_draws, torch.nn.functional.one_hot(draws, 2))  # same draws, one-hot encoded


def test_thompson_frequencies_match_an_independent_mvn_sampler():
    """A = 4 actions in 3 states: action frequencies of Thompson draws equal those of argmax over
    draws of torch's MultivariateNormal(μ, σσᵀ ⊙ ((1 - ν)K + νI)), K computed here by hand; a
    sampler ignoring the correlations is far off (the test has power)."""
    g = torch.Generator().manual_seed(3)
    b, a, e, ls, n = 3, 4, 2, 0.8, 200_000
    loc = 0.5 * torch.randn(b, a, generator=g)
    scale = 0.5 + torch.rand(b, a, generator=g)
    emb = 0.8 * torch.randn(b, a, e, generator=g)
    dist = QPosteriorThompson(loc, scale, emb, kernel=RBFKernel(ls))
    torch.manual_seed(0)
    draws = dist.sample((n,))
    assert draws.shape == (n, b)
    freq = torch.nn.functional.one_hot(draws, a).double().mean(0)
    sq = ((emb[..., :, None, :] - emb[..., None, :, :]) ** 2).sum(-1).double()
    corr = (1 - THOMPSON_NUGGET) * torch.exp(-sq / (2 * ls**2)) + THOMPSON_NUGGET * torch.eye(a, dtype=torch.float64)
    cov = scale.double()[..., :, None] * scale.double()[..., None, :] * corr
    torch.testing.assert_close(dist.covariance_matrix.double(), cov, rtol=1e-5, atol=1e-6)

    def reference(covariance):
        mvn = torch.distributions.MultivariateNormal(loc.double(), covariance_matrix=covariance)
        return torch.nn.functional.one_hot(mvn.sample((n,)).argmax(-1), a).double().mean(0)

    torch.manual_seed(1)
    ref = reference(cov)
    p = (freq + ref) / 2
    tol = 5 * (2 * p * (1 - p) / n).sqrt() + 1e-3
    assert ((freq - ref).abs() < tol).all()
    independent = reference(torch.diag_embed(scale.double() ** 2))
    assert ((independent - ref).abs() > 10 * tol).any()
    # log_prob for A > 2: the quasi-Monte Carlo integral matches the reference frequencies, sums to 1,
    # is deterministic (no global RNG) and reads any action value
    probs = dist.log_prob(torch.arange(a).unsqueeze(-1).expand(a, b)).exp().T  # [b, a]
    assert ((probs.double() - ref).abs() < tol + 3e-3).all()
    torch.testing.assert_close(probs.sum(-1), torch.ones(b), atol=1e-6, rtol=0)
    torch.manual_seed(123)
    again = dist.log_prob(draws[0])
    torch.testing.assert_close(again, probs.gather(-1, draws[0].unsqueeze(-1)).squeeze(-1).log())
    assert torch.isneginf(dist.log_prob(torch.full((b,), a))).all()


def test_thompson_log_prob_of_three_actions_reduces_to_the_two_action_formula():
    """A third action far below the others never wins: the A = 3 integral equals the exact A = 2 Φ formula."""
    loc, scale = torch.tensor([0.3, -0.2, -50.0]), torch.tensor([1.0, 0.7, 1.0])
    emb = torch.tensor([[0.0, 0.0], [0.6, -0.3], [3.0, 3.0]])
    three = QPosteriorThompson(loc, scale, emb)
    two = QPosteriorThompson(loc[:2], scale[:2], emb[:2])
    torch.testing.assert_close(three.log_prob(torch.tensor(0)).exp(), two.log_prob(torch.tensor(0)).exp(), atol=2e-3, rtol=0)
    assert torch.isneginf(three.log_prob(torch.tensor(2)))


@pytest.mark.parametrize("spec", [Categorical(4), OneHot(4, dtype=torch.int64), OneHot(4)])
def test_random_actions_in_categorical_and_one_hot_specs(spec):
    actor = QVIRLActor(spread_encoder([0.0, 0.1, 0.2, 0.3], [2.0, 2.0, 2.0, 2.0]), spec=spec)
    td = TensorDict(observation=torch.zeros(500, 3), batch_size=[500])
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(td.clone())
    action = out["action"]
    assert action.dtype == spec.dtype
    assert spec.expand(500, *spec.shape).is_in(action)
    index = action.long() if isinstance(spec, Categorical) else action.long().argmax(-1)
    if isinstance(spec, OneHot):
        assert action.shape == (500, 4) and (action.long().sum(-1) == 1).all()
    else:
        assert action.shape == (500,)
    assert set(index.tolist()) == {0, 1, 2, 3}  # near-even Thompson draws: every action appears
    torch.testing.assert_close(out["chosen_q_loc"], torch.tensor([0.0, 0.1, 0.2, 0.3])[index].unsqueeze(-1))
    torch.testing.assert_close(out["chosen_q_scale"], torch.full((500, 1), 2.0))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = actor(td.clone())["action"]
    greedy_index = greedy.long() if isinstance(spec, Categorical) else greedy.long().argmax(-1)
    assert greedy.dtype == spec.dtype and (greedy_index == 3).all()


def test_random_exploration_varies_actions_in_collector_and_rollout():
    """μ = [0, 0.1], σ = [2, 2], uncorrelated: the greedy action is always 1, a Thompson draw is
    0 with probability Φ(-0.1 / √8) ≈ 0.49."""
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    actor = QVIRLActor(spread_encoder([0.0, 0.1], [2.0, 2.0]), spec=GymEnv("CartPole-v1").action_spec)

    def collect(**kwargs):
        torch.manual_seed(0)
        collector = Collector(lambda: GymEnv("CartPole-v1"), actor, frames_per_batch=40, total_frames=40,
                              auto_register_policy_transforms=False, **kwargs)
        try:
            return torch.cat([batch["action"].argmax(-1) for batch in collector])
        finally:
            collector.shutdown()

    for kwargs in ({}, {"exploration_type": ExplorationType.RANDOM}):  # collectors default to RANDOM
        actions = collect(**kwargs)
        assert actions.numel() == 40 and set(actions.tolist()) == {0, 1}
    assert (collect(exploration_type=ExplorationType.DETERMINISTIC) == 1).all()

    env = GymEnv("CartPole-v1")
    try:
        env.set_seed(0)
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            rollout = env.rollout(30, actor, break_when_any_done=False)
        assert set(rollout["action"].argmax(-1).tolist()) == {0, 1}
        assert env.action_spec.expand(30, 2).is_in(rollout["action"])
        env.set_seed(0)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            greedy = env.rollout(30, actor, break_when_any_done=False)
        assert (greedy["action"].argmax(-1) == 1).all()
    finally:
        env.close()


# ------------------------------------------------------------------ continuous actor: determinism
def _continuous_actor(module, **kwargs):
    encoder = QVIRLEncoder(module, in_keys=["observation", "action"], num_actions=None)
    spec = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(2,))
    fixed = torch.tensor([0.5, -1.0])
    proposal = TensorDictModule(lambda obs: fixed.expand(*obs.shape[:-1], 2), in_keys=["observation"],
                                out_keys=["action"])
    return QVIRLActor(encoder, spec=spec, num_candidates=30, proposal=proposal, num_proposals=10, **kwargs), spec


def test_continuous_deterministic_evaluation_ignores_the_global_seed():
    module = QuadraticPosterior([0.3, -0.5])
    torch.manual_seed(0)
    before = torch.rand(3)
    torch.manual_seed(0)
    actor, spec = _continuous_actor(module)
    assert torch.equal(torch.rand(3), before)  # construction does not consume the global RNG
    td = TensorDict(observation=torch.randn(4, 3), batch_size=[4])

    def act(seed, kind):
        torch.manual_seed(seed)
        if kind is None:
            out = actor(td.clone())
        else:
            with set_exploration_type(kind):
                out = actor(td.clone())
        return out["action"], module.seen[-1]

    a1, c1 = act(1, ExplorationType.DETERMINISTIC)
    assert c1.shape == (4, 30, 2) and spec.expand(4, 30, 2).is_in(c1)
    for kind in [*NON_RANDOM, None]:
        a2, c2 = act(2, kind)
        assert torch.equal(a1, a2) and torch.equal(c1, c2)
    assert torch.equal(c1[0], c1[1])  # one fixed set for every state
    assert torch.equal(c1[0, 10:], actor.module[0].fixed_candidates[10:])
    # RANDOM: fresh candidates from the global RNG (seeded: reproducible; other seed: different)
    r1, rc1 = act(1, ExplorationType.RANDOM)
    r1b, rc1b = act(1, ExplorationType.RANDOM)
    _, rc2 = act(2, ExplorationType.RANDOM)
    assert torch.equal(rc1, rc1b) and torch.equal(r1, r1b)
    assert not torch.equal(rc1, rc2) and not torch.equal(rc1[:, 10:], c1[:, 10:])
    assert not torch.equal(rc1[:, 1:10], rc2[:, 1:10])  # proposal perturbations are fresh too
    # the fixed set depends on candidate_seed only, and is a non-persistent buffer
    same, _ = _continuous_actor(QuadraticPosterior([0.3, -0.5]))
    other, _ = _continuous_actor(QuadraticPosterior([0.3, -0.5]), candidate_seed=1)
    assert torch.equal(same.module[0].fixed_candidates, actor.module[0].fixed_candidates)
    assert not torch.equal(other.module[0].fixed_candidates, actor.module[0].fixed_candidates)
    assert "module.0.fixed_candidates" in dict(actor.named_buffers())
    assert not any("fixed_" in key for key in actor.state_dict())
    assert actor.to(torch.float64).module[0].fixed_candidates.dtype == torch.float64


def test_continuous_default_interaction_type_random():
    module = QuadraticPosterior([0.3, -0.5])
    actor, _ = _continuous_actor(module, default_interaction_type=ExplorationType.RANDOM)
    td = TensorDict(observation=torch.randn(4, 3), batch_size=[4])
    torch.manual_seed(1)
    actor(td.clone())
    c1 = module.seen[-1]
    torch.manual_seed(2)
    actor(td.clone())
    assert not torch.equal(c1, module.seen[-1])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        actor(td.clone())
    assert torch.equal(module.seen[-1][0, 10:], actor.module[0].fixed_candidates[10:])


def test_continuous_actor_grouped_scoring_equals_the_tensordict_path():
    """The grouped (factorised first layer) scoring of an MLP encoder picks the same actions as the
    encoder called on an expanded TensorDict, for batched and unbatched inputs."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from torchrl_qvirl import QVIRLActor, QVIRLEncoder

    from continuous_helpers import Opaque

    torch.manual_seed(0)
    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    fast = QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16, 16), activation="relu")
    slow = QVIRLEncoder(Opaque(fast.module), in_keys=("observation", "action"), num_actions=None)
    a_fast = QVIRLActor(fast, spec=spec, mode="lcb", kappa=1.0, num_candidates=30)
    a_slow = QVIRLActor(slow, spec=spec, mode="lcb", kappa=1.0, num_candidates=30)
    for batch in ([], [7], [3, 2]):
        td = TensorDict(observation=torch.randn(*batch, 5), batch_size=batch)
        out_fast, out_slow = a_fast(td.clone()), a_slow(td.clone())
        torch.testing.assert_close(out_fast["action"], out_slow["action"])
        torch.testing.assert_close(out_fast["chosen_q_loc"], out_slow["chosen_q_loc"], rtol=1e-5, atol=1e-6)
