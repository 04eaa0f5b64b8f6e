"""The post-hoc reward network (Sec. 3.2): fitted to the implied reward posterior, it scores (s, a) alone."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, RewardDistillationLoss, RewardPosteriorNetwork
from torchrl_qvirl.envs import QVIRLReward
from torchrl_qvirl.trainers import fit_reward_network


def _transitions(n, seed=0, obs_dim=4, num_actions=2):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    return TensorDict(observation=obs, action=torch.randint(num_actions, (n,), generator=g),
                      next=TensorDict(observation=obs + 0.1 * torch.randn(n, obs_dim, generator=g),
                                      terminated=torch.rand(n, 1, generator=g) < 0.05, batch_size=[n]),
                      batch_size=[n])


@pytest.fixture
def posterior():
    torch.manual_seed(0)
    loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(32,)), gamma=0.9)
    with torch.no_grad():  # a posterior with structure: scales that vary across states and actions
        loss.encoder_network_params["module", "body", "0", "weight"].mul_(3.0)
    return loss


def test_distillation_loss_is_the_kl_and_trains_only_the_network(posterior):
    net = RewardPosteriorNetwork.mlp(4, 2, num_cells=(8,))
    loss = RewardDistillationLoss(net, posterior)
    td = _transitions(16)
    out = loss(td)
    with torch.no_grad():
        t_loc, t_scale = posterior.reward_posterior(td)
        loc, scale = net.moments(td)
    hand = (scale.log() - t_scale.log() + (t_scale ** 2 + (t_loc - loc) ** 2) / (2 * scale ** 2) - 0.5).mean()
    torch.testing.assert_close(out["loss_reward_fit"], hand)
    out["loss_reward_fit"].backward()
    assert all(p.grad is not None for p in net.parameters())
    assert all(p.grad is None for p in posterior.parameters())
    assert not out["loc_abs_error"].requires_grad
    assert sorted(n for n, _ in loss.named_parameters()) == sorted(f"network.{n}" for n, _ in net.named_parameters())


def test_fitted_network_matches_the_implied_moments_on_held_out_transitions(posterior):
    net, stats = fit_reward_network(posterior, _transitions(4000, seed=1), iterations=2500, batch_size=256,
                                    lr=3e-3, num_cells=(64, 64))
    held_out = _transitions(1000, seed=2)
    with torch.no_grad():
        t_loc, t_scale = posterior.reward_posterior(held_out)
        loc, scale = net.moments(held_out)
    assert stats["history"][-1]["loss_reward_fit"] < stats["history"][0]["loss_reward_fit"]
    spread = t_loc.std()
    assert (loc - t_loc).abs().mean() < 0.15 * spread, ((loc - t_loc).abs().mean(), spread)
    assert torch.corrcoef(torch.stack([loc, t_loc]))[0, 1] > 0.95
    assert torch.corrcoef(torch.stack([scale.log(), t_scale.log()]))[0, 1] > 0.8
    # the transform reads (s, a) only: logged pairs without next states are scored
    pairs = held_out.select("observation", "action")
    QVIRLReward(net, mode="lcb", kappa=1.0, out_key="learned")(pairs)
    torch.testing.assert_close(pairs["learned"].squeeze(-1), loc - scale)


def test_bad_inputs(posterior):
    net = RewardPosteriorNetwork.mlp(4, 2)
    with pytest.raises(TypeError, match="QVIRLLoss"):
        RewardDistillationLoss(net, torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="both be discrete- or both continuous"):
        RewardDistillationLoss(RewardPosteriorNetwork.mlp(4, None, action_dim=2), posterior)
    with pytest.raises(ValueError, match="non-empty"):
        fit_reward_network(posterior, _transitions(4)[:0])
    with pytest.raises(ValueError, match="action_dim"):
        RewardPosteriorNetwork.mlp(4, None)
    with pytest.raises(KeyError, match="'next' entry"):
        QVIRLReward(posterior)(TensorDict(observation=torch.zeros(2, 4), action=torch.zeros(2, dtype=torch.long), batch_size=[2]))
