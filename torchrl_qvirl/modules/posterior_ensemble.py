"""An ensemble of K trained Q posteriors scored as one (an epistemic ensemble).

Each member k gives N(μ_k, σ_k²) at (s, a); the ensemble is their equal mixture, summarised by its
moments μ̄ = mean_k μ_k and σ̄² = mean_k σ_k² + var_k μ_k (within-member plus between-member variance),
so a risk-averse apprentice (μ̄ − κσ̄) is also averse to where the members disagree.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from torchrl_qvirl.modules.encoder import QVIRLEncoder

__all__ = ["QPosteriorEnsemble", "ensemble_encoder"]


def _mixture(outs):
    locs = torch.stack([o[0] for o in outs])
    scales = torch.stack([o[1] for o in outs])
    loc = locs.mean(0)
    var = scales.pow(2).mean(0) + locs.var(0, unbiased=False)
    return loc, var.sqrt(), outs[0][2]


class QPosteriorEnsemble(nn.Module):
    """K continuous-action posterior modules (each ``(observation, action) → (μ, σ, e)``, e.g. the
    ``.module`` of :meth:`QVIRLEncoder.mlp` encoders) → the mixture's (μ̄, σ̄, e₀), shapes as a member's
    (the embedding is member 0's: the actors read μ and σ only)."""

    num_actions = None

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        if any(getattr(m, "num_actions", None) is not None for m in members):
            raise ValueError("QPosteriorEnsemble combines continuous-action members (scoring (s, a) pairs)")
        self.members = nn.ModuleList(members)

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        return _mixture([m(observation, action) for m in self.members])

    @property
    def scores_candidate_groups(self) -> bool:
        return all(getattr(m, "scores_candidate_groups", False) for m in self.members)

    def score_candidate_groups(self, groups):
        per_member = [m.score_candidate_groups(groups) for m in self.members]
        return [_mixture([member[g] for member in per_member]) for g in range(len(groups))]


def ensemble_encoder(losses: Sequence) -> QVIRLEncoder:
    """A :class:`QVIRLEncoder` over the mixture of trained continuous-action :class:`QVIRLLoss` es'
    posteriors (each member a standalone copy of its loss's encoder with its trained parameters)."""
    members = [loss.standalone_encoder() for loss in losses]
    keys = list(members[0].in_keys)
    if any(list(m.in_keys) != keys for m in members):
        raise ValueError("the members read different keys")
    return QVIRLEncoder(QPosteriorEnsemble([m.module for m in members]), in_keys=keys, num_actions=None)
