"""Simulator-backed contrast actions for Eq. 10's KL.

The branches equal the env stepped from the same state (and a fresh env driven there), the env's own
trajectory is untouched, the replay keeps the branches beside the demonstrations' rows, and the loss's
contrast term is the hand-computed KL of R(s, a_m) = Q(s, a_m) − γ Q(s'_m, â'_m)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.envs import SimulatedContrastActions
from torchrl_qvirl.envs.safety import make_safety_env
from torchrl_qvirl.functional import gaussian_kl

from continuous_helpers import KnownPosterior

TASK = "SafetyPointGoal1-v0"


def _env(seed, branches: int | None = 4):
    env = make_safety_env(TASK, seed=seed)
    if branches:
        env.append_transform(SimulatedContrastActions(branches, seed=1))
    return env


def test_branches_equal_the_env_stepped_from_the_same_state_and_a_fresh_env_driven_there():
    env = _env(3)
    transform = env.transform[-1]
    td = env.reset()
    assert td["contrast_action"].shape == (4, 2) and td["contrast_next_observation"].shape == (4, 60)
    actions = torch.rand(15, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for a in actions[:-1]:
        td = env.step(td.set("action", a))["next"].clone()
    # the state of step 14: its recorded branches
    branched = td["contrast_next_observation"]
    fresh = _env(3, branches=None)
    ftd = fresh.reset()
    for a in actions[:-1]:  # a fresh env driven to the same state
        ftd = fresh.step(ftd.set("action", a))["next"].clone()
    torch.testing.assert_close(ftd["observation"], td["observation"], rtol=0, atol=0)
    step = fresh.step(ftd.set("action", td["contrast_action"][0]))  # the fresh env takes the first branch's action
    torch.testing.assert_close(step["next", "observation"], branched[0], rtol=0, atol=1e-6)
    assert not torch.allclose(branched[0], branched[1])  # different actions reach different states
    # transform.branches of the action actually taken is the env's next observation
    pred = transform.branches(actions[-1:])[0]
    out = env.step(td.set("action", actions[-1]))
    torch.testing.assert_close(out["next", "observation"], pred, rtol=0, atol=1e-6)


def test_branching_leaves_the_episode_unchanged():
    actions = torch.rand(60, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1

    def observations(branches):
        env = _env(5, branches)
        td, out = env.reset(), []
        for a in actions:
            td = env.step(td.set("action", a))
            out.append((td["next", "observation"], td["next", "reward"], td["next", "cost"]))
            td = td["next"].clone()
        return [torch.stack(x) for x in zip(*out)]

    for with_b, without in zip(observations(4), observations(None)):
        assert torch.equal(with_b, without)


def test_transform_checks():
    with pytest.raises(ValueError, match="num_actions"):
        SimulatedContrastActions(0)
    with pytest.raises(ValueError, match="boundary_prob"):
        SimulatedContrastActions(2, boundary_prob=2.0)
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        SimulatedContrastActions(2).branches(torch.zeros(1, 2))


def _rows(n, obs=3, act=2, m=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    data = dict(observation=torch.randn(n, obs, generator=g), action=torch.rand(n, act, generator=g),
                next=TensorDict(observation=torch.randn(n, obs, generator=g), terminated=torch.zeros(n, 1, dtype=torch.bool),
                                batch_size=[n]))
    if m:
        data["contrast_action"] = torch.rand(n, m, act, generator=g) * 2 - 1
        data["contrast_next_observation"] = torch.randn(n, m, obs, generator=g)
    return TensorDict(data, batch_size=[n])


def test_replay_keeps_the_branches_beside_the_demonstration_rows():
    replay = QVIRLReplay(_rows(20), online_capacity=50, batch_size=4, kl_batch_size=8,
                         proportions={"expert": 0.5, "online": 0.5}, seed=0)
    assert "contrast_action" not in replay.sample_kl().keys()  # no online rows yet: nothing to pad
    replay.extend_online(_rows(10, m=3, seed=1))
    kl = replay.sample_kl()
    assert kl["contrast_action"].shape == (8, 3, 2) and kl["contrast_next_observation"].shape == (8, 3, 3)
    from torchrl_qvirl.data import SOURCES

    online = kl["source"] == SOURCES.index("online")
    assert torch.equal(kl["contrast_valid"], online) and int(online.sum()) == 4
    assert float(kl["contrast_action"][~online].abs().sum()) == 0.0  # the demonstrations' rows are zeros


# a zero-width box: every sampled action (Eq. 9's contrasts, Eq. 6's candidates) is the same point, so the
# loss is deterministic and the hand computation below needs no RNG
POINT = Bounded(low=torch.tensor([0.2, -0.1]), high=torch.tensor([0.2, -0.1]), shape=(2,))


def _loss(reduction="mean", **contrast):
    return QVIRLLoss(QVIRLEncoder(KnownPosterior(), in_keys=("observation", "action"), num_actions=None),
                     contrast=ContrastActions(action_spec=POINT, num_contrast_actions=3, **contrast), kl="meanfield",
                     gamma=0.9, num_expert=10, reduction=reduction)


def test_loss_contrast_term_is_the_kl_of_the_simulated_rewards():
    base = _loss()
    sim = _loss(kl_contrast_actions=3, kl_contrast_next="simulated", kl_contrast_weight=0.5)
    sim.load_state_dict(base.state_dict())
    expert, kl = _rows(6, seed=2), _rows(8, m=3, seed=3)
    kl.set("kl_weight", torch.full((8,), 2.5))
    valid = torch.tensor([True, False, True, True, False, True, True, True])
    kl.set("contrast_valid", valid)
    data = TensorDict(expert=expert, kl=kl, batch_size=[])
    diff = sim(data)["loss_kl"] - base(data)["loss_kl"]
    # hand: R(s, a_m) moments from Lemma 1 on the transitions (s, a_m, s'_m, not terminated)
    v = valid.nonzero().squeeze(-1)
    flat = TensorDict(observation=kl["observation"][v].unsqueeze(1).expand(-1, 3, -1).reshape(-1, 3),
                      action=kl["contrast_action"][v].reshape(-1, 2),
                      next=TensorDict(observation=kl["contrast_next_observation"][v].reshape(-1, 3),
                                      terminated=torch.zeros(len(v) * 3, 1, dtype=torch.bool), batch_size=[len(v) * 3]),
                      batch_size=[len(v) * 3])
    r_loc, r_scale = base.reward_posterior(flat)
    per_row = gaussian_kl(r_loc, r_scale, torch.zeros(()), torch.ones(())).reshape(len(v), 3).mean(-1)
    torch.testing.assert_close(diff, 0.5 * (2.5 * per_row).sum() / 10)
    # per-row terms (reduction="none") put each row's share on its own row
    none = _loss(kl_contrast_actions=3, kl_contrast_next="simulated", kl_contrast_weight=0.5, reduction="none")
    none.load_state_dict(base.state_dict())
    base_none = _loss(reduction="none")
    base_none.load_state_dict(base.state_dict())
    extra = none(data)["loss_kl"] - base_none(data)["loss_kl"]
    expect = torch.zeros(8).index_add(0, v, 0.5 * 2.5 * per_row) * (6 / 10)
    torch.testing.assert_close(extra, expect)


def test_loss_simulated_contrasts_refuse_missing_data_and_skip_demonstration_batches():
    sim = _loss(kl_contrast_actions=3, kl_contrast_next="simulated")
    expert = _rows(6, seed=2)
    with pytest.raises(KeyError, match="SimulatedContrastActions"):
        sim(TensorDict(expert=expert, kl=_rows(8, seed=3), batch_size=[]))
    demo_only = _rows(8, seed=3).set("source", torch.zeros(8, dtype=torch.long))
    base = _loss()
    base.load_state_dict(sim.state_dict())
    torch.testing.assert_close(sim(TensorDict(expert=expert, kl=demo_only, batch_size=[]))["loss_kl"],
                               base(TensorDict(expert=expert, kl=demo_only, batch_size=[]))["loss_kl"])
    with pytest.raises(ValueError, match="carry 2 simulated contrast actions"):
        sim(TensorDict(expert=expert, kl=_rows(8, m=2, seed=3), batch_size=[]))
    with pytest.raises(ValueError, match="needs kl_contrast_actions"):
        _loss(kl_contrast_next="simulated")
    with pytest.raises(ValueError, match="kl_contrast_next must be"):
        _loss(kl_contrast_actions=2, kl_contrast_next="oracle")
