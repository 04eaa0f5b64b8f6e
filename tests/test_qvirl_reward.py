"""QVIRLReward: the learned reward (Lemma 1) as a TorchRL transform."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.envs import QVIRLReward, make_classic_env


@pytest.fixture
def loss():
    torch.manual_seed(0)
    return QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.9)


def _hand_moments(loss, td):
    """μ_R = μ_Q(s,a) − γ(1−d) μ_Q(s', argmax), σ_R² = σ² − 2cσσ'k + c²σ'² (App. A), by hand."""
    with torch.no_grad(), loss.encoder_network_params.to_module(loss.encoder_network):
        now = loss.encoder_network(td.select("observation").clone())
        nxt = loss.encoder_network(td["next"].select("observation").clone())
    a = td["action"].long().reshape(-1)
    rows = torch.arange(a.numel())
    q, s, e = now["q_loc"][rows, a], now["q_scale"][rows, a], now["q_embedding"][rows, a]
    b = nxt["q_loc"].argmax(-1)
    q2, s2, e2 = nxt["q_loc"][rows, b], nxt["q_scale"][rows, b], nxt["q_embedding"][rows, b]
    c = 0.9 * (~td["next", "terminated"].reshape(-1)).float()
    k = torch.exp(-0.5 * (e - e2).pow(2).sum(-1))
    return q - c * q2, (s.pow(2) - 2 * c * s * s2 * k + c.pow(2) * s2.pow(2)).sqrt()


def test_mean_and_lcb_match_lemma_1_on_env_steps(loss):
    env = make_classic_env("CartPole-v1", seed=0)
    env.append_transform(QVIRLReward(loss, mode="mean", out_key="learned"))
    env.append_transform(QVIRLReward(loss, mode="lcb", kappa=2.0, out_key="learned_lcb"))
    td = env.rollout(60, break_when_any_done=False)
    loc, scale = _hand_moments(loss, td)
    assert td["next", "terminated"].any()  # the terminal branch (R = Q) is exercised
    torch.testing.assert_close(td["next", "learned"].squeeze(-1), loc, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(td["next", "learned_lcb"].squeeze(-1), loc - 2.0 * scale, rtol=1e-5, atol=1e-5)
    assert (td["next", "reward"] == 1.0).all()  # beside: the env's reward is kept
    check_env_specs(env)


def test_replacing_the_reward_is_summed_by_reward_sum(loss):
    env = make_classic_env("CartPole-v1", seed=1, num_envs=3, reward_transform=QVIRLReward(loss))
    td = env.rollout(20, break_when_any_done=False)
    assert not (td["next", "reward"] == 1.0).all()
    first = td[0, :]  # sub-env 0 until its first done
    done = first["next", "done"].reshape(-1).nonzero()
    stop = int(done[0]) + 1 if done.numel() else first.shape[0]
    torch.testing.assert_close(first["next", "episode_reward"][stop - 1], first["next", "reward"][:stop].sum(0))
    check_env_specs(env)


def test_sample_mode_draws_once_per_episode(loss):
    env = make_classic_env("CartPole-v1", seed=2)
    env.append_transform(QVIRLReward(loss, mode="sample", seed=0))
    env.append_transform(QVIRLReward(loss, mode="mean", out_key="loc"))
    env.append_transform(QVIRLReward(loss, mode="lcb", kappa=1.0, out_key="lcb"))
    td = env.rollout(120, break_when_any_done=False)
    z = (td["next", "reward"] - td["next", "loc"]) / (td["next", "loc"] - td["next", "lcb"])
    z = z.reshape(-1)
    ends = td["next", "done"].reshape(-1).nonzero().reshape(-1).tolist()
    assert len(ends) >= 2
    episodes = []
    start = 0
    for end in ends:
        episodes.append(z[start:end + 1])
        start = end + 1
    for ep in episodes:
        torch.testing.assert_close(ep, ep[:1].expand_as(ep), rtol=1e-4, atol=1e-4)  # one draw per episode
    assert len({round(float(ep[0]), 4) for ep in episodes}) == len(episodes)  # a new draw at each reset


def test_forward_on_stored_transitions(loss):
    n = 7
    td = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n, 1)),
                    next=TensorDict(observation=torch.randn(n, 4), terminated=torch.zeros(n, 1, dtype=torch.bool),
                                    reward=torch.ones(n, 1), batch_size=[n]), batch_size=[n])
    QVIRLReward(loss, out_key="learned")(td)
    torch.testing.assert_close(td["next", "learned"].squeeze(-1), _hand_moments(loss, td)[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(KeyError, match="lacks"):
        QVIRLReward(loss)(td.exclude(("next", "terminated")))


def test_bad_arguments(loss):
    with pytest.raises(ValueError, match="mode"):
        QVIRLReward(loss, mode="median")
    with pytest.raises(ValueError, match="kappa"):
        QVIRLReward(loss, mode="lcb", kappa=-1.0)
    with pytest.raises(TypeError, match="QVIRLLoss"):
        QVIRLReward(torch.nn.Linear(2, 2))


class _LeanPolicy(torch.nn.Module):
    """CartPole's push toward the lean: deterministic, so two evaluations play the same episodes."""

    def forward(self, observation):
        return (observation[..., 2] > 0).long()


@pytest.mark.parametrize("num_envs", [1, 2])
def test_evaluation_postproc_sums_the_same_learned_reward_as_the_env_transform(loss, num_envs):
    """evaluate_episodes(postproc=QVIRLReward(...)): an episode's learned reward in one call equals the
    transform's in the env, one step at a time; the env's own reward is kept."""
    from tensordict.nn import TensorDictModule
    from torchrl_qvirl.record import evaluate_episodes

    policy = TensorDictModule(_LeanPolicy(), in_keys=["observation"], out_keys=["action"])

    def with_transform():
        env = make_classic_env("CartPole-v1")
        env.append_transform(QVIRLReward(loss, mode="lcb", kappa=1.5, out_key="learned"))
        return env

    kwargs = dict(seed=3, max_steps=200, sum_keys=("reward", "learned"), num_envs=num_envs)
    stepwise = evaluate_episodes(with_transform, policy, 3, **kwargs)
    batched = evaluate_episodes(lambda: make_classic_env("CartPole-v1"), policy, 3,
                                postproc=QVIRLReward(loss, mode="lcb", kappa=1.5, out_key="learned"), **kwargs)
    assert batched["episode_lengths"] == stepwise["episode_lengths"]
    assert batched["episode_reward"] == stepwise["episode_reward"]
    assert batched["episode_learned"] == pytest.approx(stepwise["episode_learned"], rel=1e-5, abs=1e-4)
    assert len(set(stepwise["episode_learned"])) > 1  # the episodes differ, so the comparison is not vacuous
    with pytest.raises(KeyError, match="learned"):  # without the postproc the key is missing, not zero
        evaluate_episodes(lambda: make_classic_env("CartPole-v1"), policy, 1, **kwargs)
