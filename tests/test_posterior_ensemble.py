"""The posterior ensemble: mixture moments of K posteriors, usable by the candidate actor."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.modules.posterior_ensemble import QPosteriorEnsemble, ensemble_encoder


def _losses(k=3):
    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    out = []
    for seed in range(k):
        torch.manual_seed(seed)
        out.append(QVIRLLoss(QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16,)),
                             contrast=ContrastActions(action_spec=spec)))
    return out, spec


def test_mixture_moments_by_hand():
    losses, spec = _losses()
    enc = ensemble_encoder(losses)
    obs, act = torch.randn(7, 5), torch.rand(7, 2) * 2 - 1
    td = enc(TensorDict(observation=obs, action=act, batch_size=[7]))
    locs, scales = [], []
    for loss in losses:
        with loss.encoder_network_params.to_module(loss.encoder_network):
            out = loss.encoder_network(TensorDict(observation=obs, action=act, batch_size=[7]))
        locs.append(out["q_loc"])
        scales.append(out["q_scale"])
    locs, scales = torch.stack(locs), torch.stack(scales)
    torch.testing.assert_close(td["q_loc"], locs.mean(0))
    torch.testing.assert_close(td["q_scale"], (scales.pow(2).mean(0) + locs.var(0, unbiased=False)).sqrt())
    # the grouped (factorised) scoring the actor uses gives the same moments
    cand = torch.rand(7, 4, 2) * 2 - 1
    loc, scale, _ = enc.module.score_candidate_groups([(obs, cand)])[0]
    flat = enc(TensorDict(observation=obs.unsqueeze(1).expand(7, 4, 5), action=cand, batch_size=[7, 4]))
    torch.testing.assert_close(loc, flat["q_loc"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(scale, flat["q_scale"], rtol=1e-5, atol=1e-5)


def test_ensemble_actor_acts_in_the_box_and_rejects_bad_members():
    losses, spec = _losses()
    actor = QVIRLActor(ensemble_encoder(losses), mode="quantile", quantile=0.1, spec=spec, num_candidates=16)
    out = actor(TensorDict(observation=torch.randn(3, 5), batch_size=[3]))
    assert out["action"].shape == (3, 2) and bool((out["action"].abs() <= 1).all())
    with pytest.raises(ValueError, match="at least 2"):
        QPosteriorEnsemble([losses[0].encoder_network.module])
    with pytest.raises(ValueError, match="continuous-action"):
        QPosteriorEnsemble([QVIRLEncoder.mlp(4, 2).module, QVIRLEncoder.mlp(4, 2).module])


def test_policy_loss_on_the_ensemble_scores_the_mixture_and_trains_the_policy_only():
    """PosteriorPolicyLoss over ensemble_encoder (actor.kind=policy with K > 1 members): its score is the
    mixture's μ̄ − κσ̄ at the policy's own draws, and no gradient reaches the members."""
    from torchrl.modules.distributions.utils import rsample_and_log_prob

    from torchrl_qvirl import PosteriorPolicyLoss, make_posterior_policy

    losses, spec = _losses()
    enc = ensemble_encoder(losses)
    torch.manual_seed(0)
    policy = make_posterior_policy(5, spec, num_cells=(16,))
    kappa = 1.28
    loss = PosteriorPolicyLoss(policy, enc, kappa=kappa, alpha_init=0.2, fixed_alpha=True)
    states = TensorDict(observation=torch.randn(32, 5), batch_size=[32])
    torch.manual_seed(3)
    out = loss(states)
    torch.manual_seed(3)
    action, _ = rsample_and_log_prob(policy.get_dist(states.clone()))
    locs, scales = [], []
    for member in losses:  # each member alone, moments mixed by hand
        with member.encoder_network_params.to_module(member.encoder_network):
            scored = member.encoder_network(TensorDict(observation=states["observation"], action=action, batch_size=[32]))
        locs.append(scored["q_loc"])
        scales.append(scored["q_scale"])
    locs, scales = torch.stack(locs), torch.stack(scales)
    mixture_scale = (scales.pow(2).mean(0) + locs.var(0, unbiased=False)).sqrt()
    torch.testing.assert_close(out["score_mean"], (locs.mean(0) - kappa * mixture_scale).mean().detach(), rtol=1e-5, atol=1e-5)
    out["loss_actor"].backward()
    assert all(p.grad is None for p in enc.parameters())
    assert all(p.grad is None for member in losses for p in member.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
