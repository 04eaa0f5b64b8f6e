"""train_online: collections by the perturbed apprentice go into the online storage (KL only)."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv

from torchrl_qvirl import ContrastActions, QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.trainers.online import OnlineConfig, train_online


def _pendulum_demos(n: int = 30) -> TensorDict:
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    data = env.rollout(n).reshape(-1)
    env.close()
    data["traj_id"] = torch.zeros(n, dtype=torch.long)
    return data


@pytest.mark.parametrize("num_envs", [1, 2])
def test_train_online_fills_online_storage(num_envs):
    torch.manual_seed(0)
    make_env = lambda: GymEnv("Pendulum-v1")  # noqa: E731
    spec = make_env().action_spec
    demos = _pendulum_demos()
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=spec, num_contrast_actions=8),
                     num_expert=demos.batch_size[0])
    replay = QVIRLReplay(demos, online_capacity=1000, batch_size=8, kl_batch_size=8, seed=0)
    actor = QVIRLActor(encoder, spec=spec, num_candidates=8)
    before = [p.detach().clone() for p in loss.parameters()]
    cfg = OnlineConfig(iterations=6, collect_every=3, frames_per_collect=20, num_envs=num_envs, log_every=2)
    stats = train_online(loss, replay, make_env, actor, cfg, progress=False)
    assert stats["online_frames"] == 40 and len(replay.sources["online"]) == 40
    online = replay.sources["online"][:40]
    assert spec.expand(40, 1).is_in(online["action"])
    # within each env's block of frames, consecutive rows are consecutive steps (next obs = obs)
    block = online[: 20 // num_envs]
    not_done = ~block["next", "done"][:-1].squeeze(-1)
    torch.testing.assert_close(block["next", "observation"][:-1][not_done], block["observation"][1:][not_done])
    if num_envs == 2:  # row 10 starts the second env's block: not the continuation of row 9
        assert not torch.allclose(online["observation"][10], online["next", "observation"][9])
    else:
        torch.testing.assert_close(online["observation"][10], online["next", "observation"][9])
    assert [h["iteration"] for h in stats["history"]] == [0, 2, 4, 5]
    assert any((a != b).any() for a, b in zip(before, loss.parameters()))


def test_train_online_rejects_frames_not_divisible_by_envs():
    make_env = lambda: GymEnv("Pendulum-v1")  # noqa: E731
    spec = make_env().action_spec
    demos = _pendulum_demos()
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=spec, num_contrast_actions=8))
    replay = QVIRLReplay(demos, online_capacity=100, batch_size=8)
    with pytest.raises(ValueError, match="multiple of num_envs"):
        train_online(loss, replay, make_env, QVIRLActor(encoder, spec=spec, num_candidates=4),
                     OnlineConfig(iterations=2, frames_per_collect=21, num_envs=2), progress=False)


def _online_frames(seed, num_envs=1):
    torch.manual_seed(0)
    make_env = lambda: GymEnv("Pendulum-v1")  # noqa: E731
    spec = make_env().action_spec
    demos = _pendulum_demos()
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=spec, num_contrast_actions=8))
    replay = QVIRLReplay(demos, online_capacity=100, batch_size=8, seed=0)
    train_online(loss, replay, make_env, QVIRLActor(encoder, spec=spec, num_candidates=4),
                 OnlineConfig(iterations=2, collect_every=2, frames_per_collect=10, seed=seed, num_envs=num_envs), progress=False)
    return replay.sources["online"][:10]["observation"]


@pytest.mark.parametrize("num_envs", [1, 2])
def test_train_online_seed_makes_collection_reproducible(num_envs):
    """With OnlineConfig.seed the collected episodes repeat exactly (env resets are seeded before
    the collector's first reset); another seed gives other episodes."""
    first, again, other = (_online_frames(s, num_envs) for s in (3, 3, 4))
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert not torch.allclose(first, other)


def test_train_online_trains_policy_apprentices_that_explore_with_their_random_mode():
    """policy_losses: the apprentice policies train in the same step (their parameters move, the
    posterior's too) and, with no added noise, the collector's frames come from the policy's random
    mode (not its deterministic action)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_qvirl.modules.policy import make_posterior_policy
    from torchrl_qvirl.objectives.posterior_policy import PosteriorPolicyLoss

    torch.manual_seed(0)
    make_env = lambda: GymEnv("Pendulum-v1")  # noqa: E731
    spec = make_env().action_spec
    demos = _pendulum_demos()
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(16,))
    mean, ra = (make_posterior_policy(3, spec, num_cells=(16,)) for _ in range(2))
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=spec, num_contrast_actions=8, proposal=mean,
                                                       num_proposed_contrast=4, num_next_candidates=4))
    policy_losses = {"mean": PosteriorPolicyLoss(mean, encoder), "ra": PosteriorPolicyLoss(ra, encoder, kappa=1.28)}
    replay = QVIRLReplay(demos, online_capacity=1000, batch_size=8, kl_batch_size=8, seed=0)
    before = {name: [p.detach().clone() for p in m.parameters()] for name, m in (("q", loss), ("mean", mean), ("ra", ra))}
    initial_mean = copy.deepcopy(mean)  # the policy of the first collection (iteration 0)
    cfg = OnlineConfig(iterations=4, collect_every=2, frames_per_collect=20, action_noise=0.0, log_every=1, seed=0)
    stats = train_online(loss, replay, make_env, mean, cfg, progress=False, policy_losses=policy_losses)
    for name, m in (("q", loss), ("mean", mean), ("ra", ra)):
        assert any((a != b).any() for a, b in zip(before[name], m.parameters())), name
    assert {"mean/loss_actor", "ra/loss_actor", "ra/entropy"} <= set(stats["history"][0])
    first = replay.sources["online"][:20]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = initial_mean(first.select("observation").clone())["action"]
    assert (first["action"] - greedy).abs().mean() > 0.05
