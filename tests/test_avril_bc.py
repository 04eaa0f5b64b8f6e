"""The baselines: AVRIL (checked term by term against a manual computation with known networks,
defaults of the reference code XanderJC/scalable-birl) and behavioural cloning through TorchRL's
own BCLoss."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical
from torchrl.objectives import BCLoss

from torchrl_qvirl.modules.baselines import greedy_actor, make_avril_networks, make_bc_network
from torchrl_qvirl.objectives import AVRILLoss, add_next_action
from torchrl_qvirl.trainers.offline import apprentice_actor

OBS, ACT = 3, 3
OUT_KEYS = {"loss_likelihood", "loss_kl", "loss_td", "expert_accuracy", "reward_loc_mean", "reward_scale_mean"}


def demo_batch(traj=(0, 0, 0, 1, 1, 2, 2, 2), seed=0, terminated_rows=(2, 4)):
    gen = torch.Generator().manual_seed(seed)
    n = len(traj)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[list(terminated_rows)] = True
    td = TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=torch.randint(ACT, (n,), generator=gen),
        next=TensorDict(observation=torch.randn(n, OBS, generator=gen), terminated=terminated, batch_size=[n]),
        traj_id=torch.tensor(traj),
        batch_size=[n],
    )
    return add_next_action(td)


class _Linear2(nn.Module):
    """observation -> (loc, log_scale) from one linear map with known weights."""

    def __init__(self, weight: torch.Tensor, heads: int):
        super().__init__()
        self.lin = nn.Linear(OBS, 2 * heads, bias=False)
        self.heads = heads
        with torch.no_grad():
            self.lin.weight.copy_(weight)

    def forward(self, observation):
        out = self.lin(observation)
        return out[..., : self.heads], out[..., self.heads :]


def known_networks(state_only=True, seed=1):
    gen = torch.Generator().manual_seed(seed)
    w_q = torch.randn(ACT, OBS, generator=gen)
    heads = 1 if state_only else ACT
    w_r = 0.5 * torch.randn(2 * heads, OBS, generator=gen)
    q_lin = nn.Linear(OBS, ACT, bias=False)
    with torch.no_grad():
        q_lin.weight.copy_(w_q)
    q_net = TensorDictModule(q_lin, in_keys=["observation"], out_keys=["action_value"])
    r_net = TensorDictModule(_Linear2(w_r, heads), in_keys=["observation"], out_keys=["reward_loc", "reward_log_scale"])
    return q_net, r_net, w_q, w_r


def manual_terms(td, w_q, w_r, *, gamma, next_action, prior_scale=1.0, state_only=True, nll_td=None):
    """The three AVRIL terms with plain torch: NLL on ``nll_td`` (default ``td``), TD and KL on ``td``."""
    nll_td = td if nll_td is None else nll_td
    q_e = nll_td["observation"] @ w_q.T
    a_e = nll_td["action"]
    nll = -torch.log_softmax(q_e, -1)[torch.arange(len(a_e)), a_e].mean()

    rows = torch.arange(td.batch_size[0])
    a = td["action"]
    q = td["observation"] @ w_q.T
    q_next = td["next", "observation"] @ w_q.T
    if next_action == "demonstrated":
        has = td["next", "has_action"].reshape(-1)
        a_next = torch.where(has, td["next", "action"], q_next.argmax(-1))
    else:
        a_next = q_next.argmax(-1)
    terminated = td["next", "terminated"].reshape(-1).float()
    r_sample = q[rows, a] - gamma * (1 - terminated) * q_next[rows, a_next]
    r = td["observation"] @ w_r.T
    heads = 1 if state_only else ACT
    loc, log_scale = r[:, :heads], r[:, heads:]
    if state_only:
        loc, log_scale = loc[:, 0], log_scale[:, 0]
    else:
        loc, log_scale = loc[rows, a], log_scale[rows, a]
    scale = log_scale.exp()
    log_pdf = -0.5 * ((r_sample - loc) / scale) ** 2 - log_scale - 0.5 * math.log(2 * math.pi)
    td_term = -log_pdf.mean()
    # KL(N(loc, scale^2) || N(0, prior^2)); the reference code's kl_gaussian for prior 1
    kl = (torch.log(prior_scale / scale) + (scale**2 + loc**2) / (2 * prior_scale**2) - 0.5).mean()
    return nll, td_term, kl


# ------------------------------------------------------------------ add_next_action
def test_add_next_action_values():
    td = demo_batch(traj=(0, 0, 0, 1, 1, 2, 2, 2))
    td["action"] = torch.tensor([1, 0, 2, 1, 2, 0, 2, 1])
    add_next_action(td)
    assert td["next", "action"].tolist() == [0, 2, 2, 2, 2, 2, 1, 1]
    assert td["next", "has_action"].shape == (8, 1)
    assert td["next", "has_action"].reshape(-1).tolist() == [True, True, False, True, False, True, True, False]
    # trajectory ends keep their own action as a placeholder
    ends = ~td["next", "has_action"].reshape(-1)
    assert (td["next", "action"][ends] == td["action"][ends]).all()
    assert td["action"].tolist() == [1, 0, 2, 1, 2, 0, 2, 1]  # the action itself is untouched


def test_add_next_action_column_actions_and_single_trajectory():
    td = TensorDict(action=torch.tensor([[3], [1], [4], [1]]), traj_id=torch.zeros(4, dtype=torch.long), batch_size=[4])
    add_next_action(td)
    assert td["next", "action"].tolist() == [[1], [4], [1], [1]]
    assert td["next", "has_action"].reshape(-1).tolist() == [True, True, True, False]


def test_add_next_action_on_real_pool_rows():
    from torchrl_qvirl.data import load_demonstrations, sample_trajectories

    pool = sample_trajectories(load_demonstrations("demos/CartPole-v1"), 2, seed=0)
    td = add_next_action(pool.clone())
    has = td["next", "has_action"].reshape(-1)
    assert int((~has).sum()) == 2 and not bool(has[-1])
    i = torch.nonzero(has).reshape(-1)
    assert (td["next", "action"][i] == td["action"][i + 1]).all()


# ------------------------------------------------------------------ AVRILLoss
def test_defaults_follow_reference_code():
    q_net, r_net = make_avril_networks(OBS, ACT)
    loss = AVRILLoss(q_net, r_net)
    assert loss.gamma == 1.0 and loss.lambda_td == 1.0 and loss.prior_scale == 1.0
    assert loss.next_action == "demonstrated"
    # reference defaults: 2x64 ELU, state-only reward encoder
    assert r_net(TensorDict(observation=torch.zeros(5, OBS), batch_size=[5]))["reward_loc"].shape == (5, 1)
    assert sum(isinstance(m, nn.ELU) for m in q_net.modules()) == 2
    assert [m.out_features for m in q_net.modules() if isinstance(m, nn.Linear)] == [64, 64, ACT]


def test_output_keys_and_gradients():
    torch.manual_seed(0)
    q_net, r_net = make_avril_networks(OBS, ACT, num_cells=(16,))
    loss = AVRILLoss(q_net, r_net)
    out = loss(demo_batch())
    assert set(out.keys()) == OUT_KEYS and out.batch_size == ()
    q_params = list(loss.q_network_params.values(True, True))
    r_params = list(loss.reward_network_params.values(True, True))

    def grads(term):
        loss.zero_grad(set_to_none=True)
        loss(demo_batch())[term].backward()
        norm = lambda ps: sum(float(p.grad.abs().sum()) if p.grad is not None else 0.0 for p in ps)  # noqa: E731
        return norm(q_params), norm(r_params)

    q_g, r_g = grads("loss_td")  # the TD term couples the networks
    assert q_g > 0 and r_g > 0
    q_g, r_g = grads("loss_likelihood")  # the action NLL trains the Q-network only
    assert q_g > 0 and r_g == 0
    q_g, r_g = grads("loss_kl")  # the KL trains the reward encoder only
    assert q_g == 0 and r_g > 0
    loss.zero_grad(set_to_none=True)
    total = sum(v for k, v in loss(demo_batch()).items() if k.startswith("loss_"))
    total.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in q_params + r_params)


@pytest.mark.parametrize("state_only", [True, False], ids=["state-reward", "state-action-reward"])
def test_default_terms_equal_manual_computation(state_only):
    """γ = 1 and the demonstrated next action (argmax Q on trajectory ends), as in sbirl/models.py."""
    q_net, r_net, w_q, w_r = known_networks(state_only)
    td = demo_batch()
    out = AVRILLoss(q_net, r_net)(td)
    nll, td_term, kl = manual_terms(td, w_q, w_r, gamma=1.0, next_action="demonstrated", state_only=state_only)
    torch.testing.assert_close(out["loss_likelihood"], nll)
    torch.testing.assert_close(out["loss_td"], td_term)
    torch.testing.assert_close(out["loss_kl"], kl)
    q = td["observation"] @ w_q.T
    assert float(out["expert_accuracy"]) == pytest.approx(float((q.argmax(-1) == td["action"]).float().mean()))


def test_reference_code_td_error_on_non_terminal_rows():
    """With no terminations the TD sample is exactly the reference ``q(s, a) - q(s', a'_demo)``."""
    q_net, r_net, w_q, w_r = known_networks()
    td = demo_batch(traj=(0,) * 6, terminated_rows=())
    td_ref = td[:-1]  # the reference pairs only rows with a demonstrated next action
    out = AVRILLoss(q_net, r_net)(td_ref)
    rows = torch.arange(5)
    q = td["observation"][:5] @ w_q.T
    q_next = td["next", "observation"][:5] @ w_q.T
    diff = q[rows, td["action"][:5]] - q_next[rows, td["action"][1:]]  # td = q_values_a - q_values_next_a
    r = td["observation"][:5] @ w_r.T
    ref = -torch.distributions.Normal(r[:, 0], r[:, 1].exp()).log_prob(diff).mean()
    torch.testing.assert_close(out["loss_td"], ref)


def test_paper_variant_gamma_and_max_next_action():
    q_net, r_net, w_q, w_r = known_networks()
    td = demo_batch()
    default = AVRILLoss(q_net, r_net)(td)
    paper = AVRILLoss(q_net, r_net, gamma=0.99, next_action="max")(td)
    _, td_term, kl = manual_terms(td, w_q, w_r, gamma=0.99, next_action="max")
    torch.testing.assert_close(paper["loss_td"], td_term)
    torch.testing.assert_close(paper["loss_kl"], kl)
    torch.testing.assert_close(paper["loss_likelihood"], default["loss_likelihood"])
    assert abs(float((paper["loss_td"] - default["loss_td"]).detach())) > 1e-3
    # each change alone moves the TD term too
    for kwargs in (dict(gamma=0.99), dict(next_action="max")):
        _, manual, _ = manual_terms(td, w_q, w_r, gamma=kwargs.get("gamma", 1.0),
                                    next_action=kwargs.get("next_action", "demonstrated"))
        value = AVRILLoss(q_net, r_net, **kwargs)(td)["loss_td"]
        torch.testing.assert_close(value, manual)
        assert abs(float(value - default["loss_td"])) > 1e-4


def test_lambda_and_prior_scale():
    q_net, r_net, w_q, w_r = known_networks()
    td = demo_batch()
    out = AVRILLoss(q_net, r_net, lambda_td=0.25, prior_scale=3.0)(td)
    _, td_term, kl = manual_terms(td, w_q, w_r, gamma=1.0, next_action="demonstrated", prior_scale=3.0)
    torch.testing.assert_close(out["loss_td"], 0.25 * td_term)
    torch.testing.assert_close(out["loss_kl"], kl)


def test_terminated_transitions_use_q_sa():
    q_net, r_net, w_q, w_r = known_networks()
    td = demo_batch(traj=(0,), terminated_rows=(0,))
    loss = AVRILLoss(q_net, r_net, gamma=0.99)
    out = loss(td)
    q_sa = (td["observation"] @ w_q.T)[0, td["action"][0]]
    r = td["observation"][0] @ w_r.T
    expected = -torch.distributions.Normal(r[0], r[1].exp()).log_prob(q_sa)
    torch.testing.assert_close(out["loss_td"], expected)
    moved = td.clone()
    moved["next", "observation"] = moved["next", "observation"] + 10.0
    torch.testing.assert_close(loss(moved)["loss_td"], out["loss_td"])  # s' is ignored
    moved["next", "terminated"][:] = False
    assert abs(float(loss(moved)["loss_td"] - out["loss_td"])) > 1e-3


def test_online_kl_batch_evaluates_td_and_kl_there():
    q_net, r_net, w_q, w_r = known_networks()
    expert = demo_batch(seed=0)
    kl = demo_batch(traj=tuple(range(10)), seed=5, terminated_rows=(1, 7))
    kl = kl.exclude(("next", "action"), ("next", "has_action"))  # online rows: no demonstrated a'
    loss = AVRILLoss(q_net, r_net)
    out = loss(TensorDict(expert=expert, kl=kl))
    nll, td_term, kl_term = manual_terms(kl, w_q, w_r, gamma=1.0, next_action="max", nll_td=expert)
    torch.testing.assert_close(out["loss_likelihood"], nll)
    torch.testing.assert_close(out["loss_td"], td_term)
    torch.testing.assert_close(out["loss_kl"], kl_term)
    offline = loss(TensorDict(expert=expert))
    torch.testing.assert_close(offline["loss_likelihood"], out["loss_likelihood"])
    assert abs(float(offline["loss_td"] - out["loss_td"])) > 1e-3
    # an empty kl batch falls back to the expert batch
    empty = loss(TensorDict(expert=expert, kl=kl[:0]))
    torch.testing.assert_close(empty["loss_td"], offline["loss_td"])


def test_bad_inputs():
    q_net, r_net = make_avril_networks(OBS, ACT, num_cells=(8,))
    for kwargs, match in [
        (dict(gamma=1.01), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(lambda_td=-1.0), "lambda_td"),
        (dict(prior_scale=0.0), "prior_scale"),
        (dict(next_action="soft"), "next_action"),
    ]:
        with pytest.raises(ValueError, match=match):
            AVRILLoss(q_net, r_net, **kwargs)
    loss = AVRILLoss(q_net, r_net)
    td = demo_batch()
    with pytest.raises(ValueError, match="categorical integer actions"):
        loss(td.clone().set("action", td["action"].float()))
    with pytest.raises(ValueError, match="categorical integer actions"):
        loss(td.clone().set("action", torch.nn.functional.one_hot(td["action"], ACT)))
    with pytest.raises(KeyError, match="add_next_action"):
        loss(td.exclude(("next", "action"), ("next", "has_action")))
    with pytest.raises(ValueError, match="non-empty"):
        loss(td[:0])
    # the "max" variant needs no next action
    AVRILLoss(q_net, r_net, next_action="max")(td.exclude(("next", "action"), ("next", "has_action")))


def test_avril_trains_to_imitate():
    """A few hundred full-batch Adam steps make AVRIL's greedy Q-policy imitate a threshold
    policy (measured: 0.94 training accuracy; AVRIL's TD/KL terms regularise the Q-values, so it
    does not interpolate the boundary points like BC)."""
    torch.manual_seed(0)
    td = demo_batch(traj=tuple(i // 8 for i in range(64)), seed=3, terminated_rows=(7, 15))
    td["action"] = 2 * (td["observation"][:, 0] > 0).long()
    add_next_action(td)
    q_net, r_net = make_avril_networks(OBS, ACT, num_cells=(32,))
    loss = AVRILLoss(q_net, r_net)
    assert float(loss(td)["expert_accuracy"]) < 0.7
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    first = None
    for _ in range(300):
        out = loss(td)
        total = out["loss_likelihood"] + out["loss_kl"] + out["loss_td"]
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert float(total.detach()) < first - 1.0
    accuracy = float(loss(td)["expert_accuracy"])
    assert accuracy >= 0.9
    actor = apprentice_actor("avril", loss)
    acc = (actor(td.select("observation").clone())["action"] == td["action"]).float().mean()
    assert float(acc) == pytest.approx(accuracy)


# ------------------------------------------------------------------ behavioural cloning
def test_bc_with_torchrl_bcloss_reaches_full_accuracy():
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(400, 2, generator=gen)
    margin = obs[:, 0] - 0.5 * obs[:, 1]
    obs = obs[margin.abs() > 0.2][:200]
    labels = (obs[:, 0] - 0.5 * obs[:, 1] > 0).long()
    data = TensorDict(observation=obs, action=labels, batch_size=[obs.shape[0]])
    torch.manual_seed(0)
    loss = BCLoss(make_bc_network(2, 2, num_cells=(16,)), loss_function="cross_entropy")
    actor = greedy_actor(loss.actor_network, spec=Categorical(2))

    def accuracy():
        with torch.no_grad():
            return float((actor(data.select("observation").clone())["action"] == labels).float().mean())

    assert accuracy() < 0.9  # untrained
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(300):
        out = loss(data.clone())
        opt.zero_grad()
        out["loss_bc"].backward()
        opt.step()
    with torch.no_grad():
        logits = loss.actor_network(data.select("observation").clone())["action"]
        ce = torch.nn.functional.cross_entropy(logits, labels)
    torch.testing.assert_close(loss(data.clone())["loss_bc"].detach(), ce)  # BCLoss = cross entropy
    assert accuracy() == 1.0
    # the offline trainer's apprentice is the same greedy policy
    apprentice = apprentice_actor("bc", loss, spec=Categorical(2))
    assert (apprentice(data.select("observation").clone())["action"] == labels).all()
    assert apprentice(data[:3].select("observation").clone())["action"].dtype == torch.long
