"""Networks of the baselines (AVRIL, behavioural cloning) and their greedy actors."""
from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
import torch
from torch import nn
from torchrl.modules import MLP, QValueActor

from torchrl_qvirl.modules.action_box import action_box, uniform_box_actions
from torchrl_qvirl.modules.encoder import _ACTIVATIONS, _ConcatInputs
from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = ["MeanActionEnsemble", "make_avril_networks", "make_bc_network", "make_continuous_bc_actor", "greedy_actor"]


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
    standardizer: InputStandardizer | None = None,
) -> TensorDictModule:
    """Deterministic actor for continuous behavioural cloning with TorchRL's
    :class:`~torchrl.objectives.BCLoss` (``loss_function="l2"``): observation → action in the box
    of the ``Bounded`` ``action_spec`` (observation standardised first by ``standardizer``)."""
    low = action_spec.space.low.reshape(-1, action_spec.shape[-1])[0]
    high = action_spec.space.high.reshape(-1, action_spec.shape[-1])[0]
    body = _mlp(obs_dim, low.numel(), num_cells, activation)
    if standardizer is not None:
        body = nn.Sequential(standardizer, body)
    head = _BoundedHead(body, low, high)
    return TensorDictModule(head, in_keys=[observation_key], out_keys=[action_key])


def make_continuous_avril_networks(
    obs_dim: int,
    action_dim: int,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation: str = "relu",
    observation_key="observation",
    action_key="action",
    standardizer: InputStandardizer | None = None,
) -> tuple[TensorDictModule, TensorDictModule]:
    """Continuous-action AVRIL networks: Q over (s, a) (``action_value [*B, 1]``) and a state-only
    reward encoder (``reward_loc``, ``reward_log_scale`` ``[*B, 1]``), for
    ``AVRILLoss(..., contrast=ContrastActions(action_spec=...))``."""
    q_net = TensorDictModule(_ConcatInputs(_mlp(obs_dim + action_dim, 1, num_cells, activation), standardizer),
                             in_keys=[observation_key, action_key], out_keys=["action_value"])
    body = _mlp(obs_dim, 2, num_cells, activation)
    if standardizer is not None:
        body = nn.Sequential(standardizer, body)
    reward_net = TensorDictModule(_LocLogScale(body, 1), in_keys=[observation_key],
                                  out_keys=["reward_loc", "reward_log_scale"])
    return q_net, reward_net


class CandidateArgmaxActor(TensorDictModuleBase):
    """Continuous greedy actor for a Q-network over (s, a): argmax of ``Q(s, a_n)`` over
    ``num_candidates`` uniform actions from the ``Bounded`` spec (App. B.3) — AVRIL's apprentice."""

    def __init__(self, q_network: TensorDictModule, spec, num_candidates: int = 100,
                 action_key="action", action_value_key="action_value"):
        super().__init__()
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        self.q_network, self.spec_, self.num_candidates = q_network, spec, int(num_candidates)
        low, high = action_box(spec)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.action_key, self.action_value_key = action_key, action_value_key
        self.in_keys = [k for k in q_network.in_keys if k != action_key]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        candidates = uniform_box_actions(self.action_low, self.action_high, batch, self.num_candidates)
        td = tensordict.select(*self.in_keys).unsqueeze(-1).expand(*batch, self.num_candidates).clone(False)
        td.set(self.action_key, candidates)
        q = self.q_network(td).get(self.action_value_key)
        if q.shape[-1:] == (1,) and q.ndim == len(batch) + 2:
            q = q.squeeze(-1)
        index = q.argmax(-1)[..., None, None].expand(*batch, 1, candidates.shape[-1])
        tensordict.set(self.action_key, candidates.gather(-2, index).squeeze(-2))
        return tensordict


class MeanActionEnsemble(TensorDictModuleBase):
    """K deterministic continuous actors (e.g. :func:`make_continuous_bc_actor` of K seeds) as one: the
    mean of their actions ``[*B, act_dim]`` (inside the box when every member's is, the box being convex).
    The control for the QVIRL posterior ensemble: it asks whether averaging K behavioural
    clones gains what averaging K posteriors does. Not :class:`tensordict.nn.EnsembleModule`: that vmaps
    one module over stacked parameters and returns every member's output; this takes trained members
    as they are and returns their mean."""

    def __init__(self, actors, action_key="action"):
        super().__init__()
        if len(actors) < 2:
            raise ValueError(f"an ensemble needs at least 2 actors, got {len(actors)}")
        keys = list(actors[0].in_keys)
        if any(list(a.in_keys) != keys for a in actors):
            raise ValueError("the actors read different keys")
        self.actors = nn.ModuleList(actors)
        self.action_key = action_key
        self.in_keys, self.out_keys = keys, [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.in_keys)
        actions = torch.stack([actor(inputs.clone(False)).get(self.action_key) for actor in self.actors])
        tensordict.set(self.action_key, actions.mean(0))
        return tensordict
