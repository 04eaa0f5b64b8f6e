"""A network encoding the reward posterior directly (Sec. 3.2: "fit a further variational
distribution to encode the reward posterior directly"): N(μ_R(s, a), σ_R(s, a)²) from (s, a) alone.

The implied reward posterior of Lemma 1 needs the next state s'; this network is fitted to it
(:class:`~torchrl_qvirl.objectives.RewardDistillationLoss`, :func:`~torchrl_qvirl.trainers.fit_reward_network`)
and then scores (s, a) pairs where no next state is logged.

Outputs: discrete actions, one head per action: ``reward_loc [*B, A]``, ``reward_scale [*B, A]``;
continuous actions, over concat(s, a): ``reward_loc [*B]``, ``reward_scale [*B]``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_qvirl.modules.encoder import LOG_SCALE_MAX, LOG_SCALE_MIN, _ACTIVATIONS
from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = ["RewardPosteriorNetwork"]


class _RewardHeads(nn.Module):
    """``[*B, F] → (μ_R, σ_R)`` with ``heads`` outputs each (squeezed when ``num_actions`` is None);
    the observation standardised first, actions concatenated for the continuous form."""

    def __init__(self, obs_dim: int, num_actions: int | None, action_dim: int | None, num_cells, activation,
                 standardizer: InputStandardizer | None):
        super().__init__()
        self.num_actions = num_actions
        heads = 1 if num_actions is None else num_actions
        in_features = obs_dim + (action_dim if num_actions is None else 0)
        self.body = MLP(in_features=in_features, out_features=2 * heads, num_cells=list(num_cells),
                        activation_class=_ACTIVATIONS[activation])
        self.standardizer = standardizer

    def forward(self, observation: torch.Tensor, action: torch.Tensor | None = None):
        if self.standardizer is not None:
            observation = self.standardizer(observation)
        x = observation if action is None else torch.cat([observation, action.to(observation.dtype)], -1)
        out = self.body(x).unflatten(-1, (-1, 2))
        loc, scale = out[..., 0], out[..., 1].clamp(LOG_SCALE_MIN, LOG_SCALE_MAX).exp()
        if self.num_actions is None:
            loc, scale = loc.squeeze(-1), scale.squeeze(-1)
        return loc, scale


class RewardPosteriorNetwork(TensorDictModule):
    """The reward posterior as a :class:`~tensordict.nn.TensorDictModule`: reads the observation
    (and the action, continuous form) and writes ``reward_loc`` / ``reward_scale``.

    Examples:
        >>> net = RewardPosteriorNetwork.mlp(obs_dim=4, num_actions=2)
        >>> td = net(TensorDict(observation=torch.randn(8, 4), batch_size=[8]))
        >>> td["reward_loc"].shape
        torch.Size([8, 2])
    """

    @classmethod
    def mlp(
        cls,
        obs_dim: int,
        num_actions: int | None,
        *,
        action_dim: int | None = None,
        num_cells: Sequence[int] = (64, 64),
        activation: str = "elu",
        standardizer: InputStandardizer | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> RewardPosteriorNetwork:
        """Discrete: ``num_actions`` heads over the observation; continuous (``num_actions=None``,
        ``action_dim`` given): one head over concat(observation, action)."""
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        if num_actions is None and action_dim is None:
            raise ValueError("a continuous reward network (num_actions=None) needs action_dim")
        heads = _RewardHeads(obs_dim, num_actions, action_dim, num_cells, activation, standardizer)
        in_keys = [observation_key] if num_actions is not None else [observation_key, action_key]
        net = cls(heads, in_keys=in_keys, out_keys=["reward_loc", "reward_scale"])
        net.action_key = action_key
        return net

    @property
    def num_actions(self) -> int | None:
        return self.module.num_actions

    def moments(self, td, action_space: str = "categorical") -> tuple[torch.Tensor, torch.Tensor]:
        """(μ_R, σ_R) ``[*B]`` at the action of ``td`` (an index ``[*B]`` / ``[*B, 1]`` or one-hot
        ``[*B, A]`` for discrete actions)."""
        out = self(td.select(*self.in_keys).copy())
        loc, scale = out["reward_loc"], out["reward_scale"]
        if self.num_actions is None:
            return loc, scale
        action = td.get(self.action_key)
        if action_space in ("one_hot", "one-hot"):
            index = action.to(torch.uint8).argmax(-1) if action.dtype == torch.bool else action.argmax(-1)
        else:
            index = action.reshape(loc.shape[:-1]).long()
        take = lambda x: x.gather(-1, index.unsqueeze(-1)).squeeze(-1)  # noqa: E731
        return take(loc), take(scale)
