"""The posterior ensemble (Safety H3): mixture moments of K posteriors, usable by the candidate actor."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.modules.posterior_ensemble import QPosteriorEnsemble, ensemble_encoder


def _losses(k=3):
    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    out = []
    for seed in range(k):
        torch.manual_seed(seed)
        out.append(QVIRLLoss(QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16,)), action_spec=spec))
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
