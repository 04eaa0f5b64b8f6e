"""Test doubles of continuous-action encoders shared by the loss, actor and policy tests."""
from __future__ import annotations

import torch
from torch import nn

OBS, ACT = 3, 2


class KnownPosterior(nn.Module):
    """μ(s, a) = −‖a − W s‖², σ(s, a) = 0.5 + 0.1‖a‖, e(s, a) = a (so k depends on the actions)."""

    num_actions = None

    def __init__(self, obs_dim: int = OBS, act_dim: int = ACT):
        super().__init__()
        self.weight = nn.Parameter(0.3 * torch.randn(act_dim, obs_dim, generator=torch.Generator().manual_seed(2)))

    def forward(self, observation, action):
        while observation.ndim < action.ndim:
            observation = observation.unsqueeze(-2)
        target = observation @ self.weight.T
        return -(action - target).pow(2).sum(-1), 0.5 + 0.1 * action.norm(dim=-1), action


class Opaque(nn.Module):
    """Wraps an (s, a) network and hides its ``score_candidate_groups``: forces the generic path."""

    num_actions = None

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, observation, action):
        return self.inner(observation, action)
