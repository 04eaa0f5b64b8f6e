"""Networks of the baselines (AVRIL, behavioural cloning) and their greedy actors."""
from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, QValueActor

from torchrl_qvirl.modules.encoder import _ACTIVATIONS

__all__ = ["make_avril_networks", "make_bc_network", "make_continuous_bc_actor", "greedy_actor"]


def _mlp(in_features: int, out_features: int, num_cells: Sequence[int], activation: str) -> MLP:
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
    return MLP(in_features=in_features, out_features=out_features, num_cells=list(num_cells),
               activation_class=_ACTIVATIONS[activation])


class _LocLogScale(nn.Module):
    def __init__(self, body: nn.Module, heads: int):
        super().__init__()
        self.body, self.heads = body, heads

    def forward(self, observation):
        out = self.body(observation)
        return out[..., : self.heads], out[..., self.heads :]


def make_avril_networks(
    obs_dim: int,
    num_actions: int,
    *,
    num_cells: Sequence[int] = (64, 64),
    activation: str = "elu",
    state_only: bool = True,
    observation_key="observation",
) -> tuple[TensorDictModule, TensorDictModule]:
    """AVRIL's Q-network (``action_value [*B, A]``) and reward encoder (``reward_loc``,
    ``reward_log_scale``: ``[*B, 1]`` state-only, the reference code's default, or ``[*B, A]``)."""
    q_net = TensorDictModule(_mlp(obs_dim, num_actions, num_cells, activation),
                             in_keys=[observation_key], out_keys=["action_value"])
    heads = 1 if state_only else num_actions
    reward_net = TensorDictModule(_LocLogScale(_mlp(obs_dim, 2 * heads, num_cells, activation), heads),
                                  in_keys=[observation_key], out_keys=["reward_loc", "reward_log_scale"])
    return q_net, reward_net


def make_bc_network(
    obs_dim: int,
    num_actions: int,
    *,
    num_cells: Sequence[int] = (64, 64),
    activation: str = "elu",
    observation_key="observation",
    logits_key="action",
) -> TensorDictModule:
    """Logits network for TorchRL's :class:`~torchrl.objectives.BCLoss` with
    ``loss_function="cross_entropy"`` (it writes the logits at the loss's action key)."""
    return TensorDictModule(_mlp(obs_dim, num_actions, num_cells, activation),
                            in_keys=[observation_key], out_keys=[logits_key])


def greedy_actor(network: TensorDictModule, spec=None, action_value_key="action_value") -> QValueActor:
    """A TorchRL :class:`QValueActor` taking argmax of ``network``'s first output (Q-values or
    logits) — the apprentice of AVRIL and BC."""
    module = TensorDictModule(network.module, in_keys=network.in_keys, out_keys=[action_value_key])
    return QValueActor(module, in_keys=network.in_keys, spec=spec,
                       action_space=None if spec is not None else "categorical",
                       action_value_key=action_value_key)


class _BoundedHead(nn.Module):
    """MLP → tanh → affine map onto the action box [low, high]."""

    def __init__(self, body: nn.Module, low, high):
        super().__init__()
        self.body = body
        self.register_buffer("low", low.clone().float())
        self.register_buffer("high", high.clone().float())

    def forward(self, observation):
        return self.low + (self.high - self.low) * 0.5 * (self.body(observation).tanh() + 1.0)


def make_continuous_bc_actor(
    obs_dim: int,
    action_spec,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation: str = "relu",
    observation_key="observation",
    action_key="action",
) -> TensorDictModule:
    """Deterministic actor for continuous behavioural cloning with TorchRL's
    :class:`~torchrl.objectives.BCLoss` (``loss_function="l2"``): observation → action in the box
    of the ``Bounded`` ``action_spec``."""
    low = action_spec.space.low.reshape(-1, action_spec.shape[-1])[0]
    high = action_spec.space.high.reshape(-1, action_spec.shape[-1])[0]
    head = _BoundedHead(_mlp(obs_dim, low.numel(), num_cells, activation), low, high)
    return TensorDictModule(head, in_keys=[observation_key], out_keys=[action_key])
