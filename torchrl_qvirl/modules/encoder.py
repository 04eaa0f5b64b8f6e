"""Encoders of the Gaussian Q-value posterior q_θ (Sec. 3.1, Eq. 3, Fig. 1).

For each state-action pair an encoder produces μ_Q(s, a), σ_Q(s, a) and an embedding e(s, a);
a kernel over embeddings gives the correlations, so Σ_Q = σσᵀ ⊙ k(e, e').

Output shapes (discrete actions, one head per action): ``q_loc [*B, A]``, ``q_scale [*B, A]``,
``q_embedding [*B, A, E]``. Continuous actions (the encoder reads the (s, a) pair):
``q_loc [*B]``, ``q_scale [*B]``, ``q_embedding [*B, E]``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = [
    "QVIRLEncoder",
    "QPosteriorMLP",
    "TabularQPosterior",
    "LOG_SCALE_MIN",
    "LOG_SCALE_MAX",
    "DEFAULT_OUT_KEYS",
]

#: Bounds on log σ_Q: keep σ_Q in [4.5e-5, 2.2e4] so that exp never under/overflows in float32.
LOG_SCALE_MIN = -10.0
LOG_SCALE_MAX = 10.0
DEFAULT_OUT_KEYS = ("q_loc", "q_scale", "q_embedding")

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def _activation_name(activation) -> str | None:
    """The name of a built-in activation (``None`` for a custom class: such an encoder cannot be rebuilt
    from its :attr:`QVIRLEncoder.build_config`)."""
    if isinstance(activation, str):
        return activation
    return next((name for name, act in _ACTIVATIONS.items() if act is activation), None)


def _scale_from_log(log_scale: torch.Tensor) -> torch.Tensor:
    return log_scale.clamp(LOG_SCALE_MIN, LOG_SCALE_MAX).exp()


def _check_matmul_dtype(dtype) -> torch.dtype | None:
    if dtype in (None, "float32", torch.float32):
        return None
    if dtype in ("bfloat16", torch.bfloat16):
        return torch.bfloat16
    raise ValueError(f"matmul_dtype must be None, 'float32' or 'bfloat16', got {dtype!r}")


class QPosteriorMLP(nn.Module):
    """MLP head: input features ``[*B, in_features]`` → (μ_Q, σ_Q, e) for ``num_actions`` heads.

    ``num_actions=None`` is the continuous-action form: the input is the concatenated (s, a) and a
    single head is produced (outputs without the action dimension).

    Args:
        in_features: observation size (discrete) or observation + action size (continuous).
        num_actions: number of discrete actions A, or ``None``.
        embedding_dim: E (paper: 4).
        num_cells: hidden sizes (paper: (64, 64) classic control, (128, 128) MuJoCo/Safety).
        activation: ``"elu"`` (classic control) or ``"relu"`` (MuJoCo/Safety), or an ``nn.Module`` class.
        init_scale: initial σ_Q (bias of the log σ head).
        matmul_dtype: ``"bfloat16"`` runs the hidden layers under ``torch.autocast`` (AMX/AVX512-BF16
            matmuls on CPU, tensor cores on GPU); the output layer and everything after it (kernel,
            Eq. 9, the KL) stay float32. ``None`` / ``"float32"``: all float32.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.modules import QPosteriorMLP
        >>> _ = torch.manual_seed(0)
        >>> head = QPosteriorMLP(4, 3, embedding_dim=4, num_cells=(16,))      # discrete: 3 actions
        >>> loc, scale, emb = head(torch.randn(5, 4))
        >>> loc.shape, scale.shape, emb.shape
        (torch.Size([5, 3]), torch.Size([5, 3]), torch.Size([5, 3, 4]))
        >>> bool((scale > 0).all())
        True
        >>> loc, scale, emb = QPosteriorMLP(4 + 2, None, num_cells=(16,))(torch.randn(5, 6))   # continuous: (s, a)
        >>> loc.shape, emb.shape
        (torch.Size([5]), torch.Size([5, 4]))
    """

    def __init__(
        self,
        in_features: int,
        num_actions: int | None,
        embedding_dim: int = 4,
        num_cells: Sequence[int] = (64, 64),
        activation: str | type[nn.Module] = "elu",
        init_scale: float = 1.0,
        matmul_dtype: torch.dtype | str | None = None,
    ):
        super().__init__()
        self.matmul_dtype = _check_matmul_dtype(matmul_dtype)
        if isinstance(activation, str):
            if activation not in _ACTIVATIONS:
                raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
            activation = _ACTIVATIONS[activation]
        if init_scale <= 0:
            raise ValueError(f"init_scale must be positive, got {init_scale}")
        self.num_actions = num_actions
        self.embedding_dim = embedding_dim
        self.init_scale = float(init_scale)
        heads = 1 if num_actions is None else num_actions
        self.body = MLP(
            in_features=in_features,
            out_features=heads * (2 + embedding_dim),
            num_cells=list(num_cells),
            activation_class=activation,
        )
        self._init_scale_bias()

    def _init_scale_bias(self) -> None:
        """The log σ_Q head's bias at log(init_scale) (in place)."""
        heads = 1 if self.num_actions is None else self.num_actions
        with torch.no_grad():
            bias = self.body[-1].bias.view(heads, 2 + self.embedding_dim)
            bias[:, 1] = math.log(self.init_scale)

    def reset_parameters(self) -> None:
        """Fresh weights as at construction: every linear layer's default initialisation, then the
        log σ_Q bias at log(init_scale) (in place, so a loss's functional parameters are reset too; called
        by ``reset_parameters_recursive`` after the layers themselves)."""
        for layer in self.body.modules():
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        self._init_scale_bias()

    def forward(self, features: torch.Tensor):
        if len(self.body) == 1:  # no hidden layer
            return self.head(features)
        return self.head(self.hidden(self.first_layer(features)))

    def _autocast(self, like: torch.Tensor):
        """Autocast to ``matmul_dtype`` on ``like``'s device (a no-op context when float32)."""
        dtype = self.matmul_dtype or torch.bfloat16
        return torch.autocast(like.device.type, dtype=dtype, enabled=self.matmul_dtype is not None)

    def first_layer(self, features: torch.Tensor) -> torch.Tensor:
        """Pre-activation of the first hidden layer: ``[*B, in_features] → [*B, H₁]``."""
        with self._autocast(features):
            return self.body[0](features)

    def hidden(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """The rest of the hidden stack: first layer's pre-activation ``[*B, H₁]`` → last hidden
        features ``[*B, H]``. Matmuls in ``matmul_dtype`` when set."""
        h = pre_activation
        with self._autocast(h):
            for layer in list(self.body)[1:-1]:
                h = layer(h)
        return h

    def head(self, h: torch.Tensor):
        """The output layer, always in float32 (μ_Q, log σ_Q and e feed Eq. 9 and the KL):
        ``[*B, H] → (μ_Q, σ_Q, e)``."""
        heads = 1 if self.num_actions is None else self.num_actions
        last = self.body[-1]
        out = nn.functional.linear(h.to(last.weight.dtype), last.weight, last.bias)
        out = out.unflatten(-1, (heads, 2 + self.embedding_dim))
        loc, log_scale, emb = out[..., 0], out[..., 1], out[..., 2:]
        if self.num_actions is None:
            loc, log_scale, emb = loc.squeeze(-1), log_scale.squeeze(-1), emb.squeeze(-2)
        return loc, _scale_from_log(log_scale), emb


class TabularQPosterior(nn.Module):
    """Free parameters μ_Q(s, a), log σ_Q(s, a), e(s, a) for a finite MDP (App. D).

    Input: one-hot states ``[*B, S]`` (float or bool) or integer state indices ``[*B]`` / ``[*B, 1]``
    (an integer one-hot cannot be told from indices: cast it to float or bool first).
    Output: ``[*B, A]``, ``[*B, A]``, ``[*B, A, E]``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.modules import TabularQPosterior
        >>> table = TabularQPosterior(num_states=9, num_actions=4, init_scale=66.0, generator=torch.Generator().manual_seed(0))
        >>> loc, scale, emb = table(torch.tensor([0, 4]))                    # state indices [B=2]
        >>> loc.shape, scale.shape, emb.shape
        (torch.Size([2, 4]), torch.Size([2, 4]), torch.Size([2, 4, 4]))
        >>> [round(v, 3) for v in scale[0].tolist()]                         # sigma_Q starts at init_scale
        [66.0, 66.0, 66.0, 66.0]
        >>> one_hot = torch.nn.functional.one_hot(torch.tensor([0, 4]), 9).float()
        >>> torch.equal(table(one_hot)[2], emb)                              # one-hot states read the same rows
        True
    """

    def __init__(
        self,
        num_states: int,
        num_actions: int,
        embedding_dim: int = 4,
        init_scale: float = 1.0,
        embedding_init_std: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if init_scale <= 0:
            raise ValueError(f"init_scale must be positive, got {init_scale}")
        self.num_states, self.num_actions, self.embedding_dim = num_states, num_actions, embedding_dim
        self.init_scale, self.embedding_init_std = float(init_scale), float(embedding_init_std)
        self.loc = nn.Parameter(torch.zeros(num_states, num_actions))
        self.log_scale = nn.Parameter(torch.full((num_states, num_actions), math.log(init_scale)))
        emb = torch.randn(num_states, num_actions, embedding_dim, generator=generator)
        self.embedding = nn.Parameter(embedding_init_std * emb)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The construction's initialisation, in place: μ_Q = 0, σ_Q = init_scale, and fresh embeddings
        ``embedding_init_std · N(0, 1)`` (from ``generator``, default the global one)."""
        with torch.no_grad():
            self.loc.zero_()
            self.log_scale.fill_(math.log(self.init_scale))
            emb = torch.randn(self.embedding.shape, generator=generator, dtype=self.embedding.dtype)
            self.embedding.copy_(self.embedding_init_std * emb.to(self.embedding.device))

    def forward(self, state: torch.Tensor):
        if state.is_floating_point() or state.dtype == torch.bool:
            if state.shape[-1] != self.num_states:
                raise ValueError(
                    f"one-hot state must have last dim {self.num_states}, got {tuple(state.shape)}"
                )
            index = (state.to(torch.uint8) if state.dtype == torch.bool else state).argmax(-1)
        else:
            index = state
            if index.shape[-1:] == (1,):
                index = index.squeeze(-1)
        return self.loc[index], _scale_from_log(self.log_scale[index]), self.embedding[index]

    def table(self):
        """(μ_Q [S, A], σ_Q [S, A], e [S, A, E]) for every state."""
        return self.loc, _scale_from_log(self.log_scale), self.embedding


class QVIRLEncoder(TensorDictModule):
    """The Q-value posterior encoder as a :class:`~tensordict.nn.TensorDictModule`.

    Reads ``in_keys`` (default ``["observation"]``, plus ``"action"`` for continuous actions) and
    writes ``q_loc``, ``q_scale``, ``q_embedding`` (shapes in the module docstring).

    Build it with :meth:`mlp` or :meth:`tabular`, or wrap any module returning the triple.

    Examples:
        >>> enc = QVIRLEncoder.mlp(obs_dim=4, num_actions=2)
        >>> td = enc(TensorDict(observation=torch.randn(8, 4), batch_size=[8]))
        >>> td["q_loc"].shape, td["q_embedding"].shape
        (torch.Size([8, 2]), torch.Size([8, 2, 4]))
    """

    def __init__(
        self,
        module: nn.Module,
        in_keys: Sequence[NestedKey] = ("observation",),
        out_keys: Sequence[NestedKey] = DEFAULT_OUT_KEYS,
        num_actions: int | None = None,
    ):
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must be (loc, scale, embedding) keys, got {out_keys}")
        super().__init__(module, in_keys=list(in_keys), out_keys=list(out_keys))
        #: how :meth:`mlp` / :meth:`tabular` built this encoder (``None`` for a wrapped custom module)
        self.build_config: dict | None = None
        self.num_actions = num_actions if num_actions is not None else getattr(module, "num_actions", None)

    @property
    def continuous(self) -> bool:
        """True when the encoder scores (s, a) pairs (continuous actions) rather than all actions."""
        return self.num_actions is None

    @classmethod
    def mlp(
        cls,
        obs_dim: int,
        num_actions: int | None,
        *,
        action_dim: int | None = None,
        embedding_dim: int = 4,
        num_cells: Sequence[int] = (64, 64),
        activation: str | type[nn.Module] = "elu",
        init_scale: float = 1.0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        standardizer: InputStandardizer | None = None,
        action_standardizer: InputStandardizer | None = None,
        matmul_dtype: torch.dtype | str | None = None,
    ) -> QVIRLEncoder:
        """MLP encoder. Discrete: ``num_actions`` heads over the observation. Continuous
        (``num_actions=None``, ``action_dim`` given): one head over ``cat(observation, action)``.
        ``standardizer`` (``[obs_dim]`` statistics, e.g. ``InputStandardizer.from_data(demos["observation"])``)
        standardises the observation inside the module; ``action_standardizer`` (``[action_dim]``,
        continuous only) the action, e.g. ``InputStandardizer(box centre, box half-width)`` to map a
        narrow action box onto [−1, 1]. ``matmul_dtype="bfloat16"``: hidden layers in bfloat16 (see
        :class:`QPosteriorMLP`)."""
        if standardizer is not None and standardizer.loc.shape[0] != obs_dim:
            raise ValueError(f"standardizer has {standardizer.loc.shape[0]} features, obs_dim is {obs_dim}")
        if action_standardizer is not None and (num_actions is not None or action_standardizer.loc.shape[0] != action_dim):
            raise ValueError("action_standardizer needs a continuous encoder (num_actions=None) with "
                             f"action_dim={action_standardizer.loc.shape[0]} features, got num_actions={num_actions}, "
                             f"action_dim={action_dim}")
        build_config = {
            "builder": "mlp", "obs_dim": int(obs_dim), "num_actions": num_actions, "action_dim": action_dim,
            "embedding_dim": int(embedding_dim), "num_cells": [int(c) for c in num_cells],
            "activation": _activation_name(activation), "init_scale": float(init_scale),
            "observation_key": observation_key, "action_key": action_key,
            "standardizer": standardizer is not None,
            "action_standardizer": action_standardizer is not None,
            "matmul_dtype": None if _check_matmul_dtype(matmul_dtype) is None else "bfloat16",
        }
        if num_actions is None:
            if action_dim is None:
                raise ValueError("continuous encoder (num_actions=None) needs action_dim")
            net = QPosteriorMLP(obs_dim + action_dim, None, embedding_dim, num_cells, activation, init_scale, matmul_dtype)
            encoder = cls(_ConcatInputs(net, standardizer, action_standardizer), in_keys=(observation_key, action_key),
                          num_actions=None)
        else:
            net = QPosteriorMLP(obs_dim, num_actions, embedding_dim, num_cells, activation, init_scale, matmul_dtype)
            if standardizer is not None:
                net = _Standardized(net, standardizer)
            encoder = cls(net, in_keys=(observation_key,), num_actions=num_actions)
        encoder.build_config = build_config
        return encoder

    @classmethod
    def tabular(
        cls,
        num_states: int,
        num_actions: int,
        *,
        embedding_dim: int = 4,
        init_scale: float = 1.0,
        embedding_init_std: float = 1.0,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = "observation",
    ) -> QVIRLEncoder:
        """Tabular encoder with free parameters per (s, a) for a finite MDP."""
        net = TabularQPosterior(num_states, num_actions, embedding_dim, init_scale, embedding_init_std, generator)
        encoder = cls(net, in_keys=(observation_key,), num_actions=num_actions)
        encoder.build_config = {
            "builder": "tabular", "num_states": int(num_states), "num_actions": int(num_actions),
            "embedding_dim": int(embedding_dim), "init_scale": float(init_scale),
            "embedding_init_std": float(embedding_init_std), "observation_key": observation_key,
        }
        return encoder

    @classmethod
    def from_build_config(cls, config: dict) -> QVIRLEncoder:
        """A fresh encoder of the same architecture as the one whose :attr:`build_config` this is
        (weights and standardizer statistics are then loaded from a ``state_dict``)."""
        config = dict(config)
        builder = config.pop("builder", None)
        if builder == "tabular":
            return cls.tabular(**config)
        if builder != "mlp":
            raise ValueError(f"unknown encoder builder {builder!r} (expected 'mlp' or 'tabular')")
        obs_dim = config["obs_dim"]
        if config.pop("standardizer"):
            config["standardizer"] = InputStandardizer(torch.zeros(obs_dim), torch.ones(obs_dim))
        if config.pop("action_standardizer", False):  # absent in models saved before the option
            act = config["action_dim"]
            config["action_standardizer"] = InputStandardizer(torch.zeros(act), torch.ones(act))
        return cls.mlp(**config)


class _Standardized(nn.Module):
    """Standardise the observation, then apply the wrapped module."""

    def __init__(self, module: nn.Module, standardizer: InputStandardizer):
        super().__init__()
        self.module, self.standardizer = module, standardizer
        self.num_actions = getattr(module, "num_actions", None)

    def forward(self, observation: torch.Tensor):
        return self.module(self.standardizer(observation))


class _ConcatInputs(nn.Module):
    """Concatenate (observation, action) along the feature dim before the wrapped module
    (each standardised first when its standardizer is given)."""

    def __init__(self, module: nn.Module, standardizer: InputStandardizer | None = None,
                 action_standardizer: InputStandardizer | None = None):
        super().__init__()
        self.module = module
        self.standardizer = standardizer
        self.action_standardizer = action_standardizer
        self.num_actions = None

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        if self.standardizer is not None:
            observation = self.standardizer(observation)
        if self.action_standardizer is not None:
            action = self.action_standardizer(action)
        # Candidate actions [*B, N, act] score against one observation [*B, obs].
        while observation.ndim < action.ndim:
            observation = observation.unsqueeze(-2)
        batch = torch.broadcast_shapes(observation.shape[:-1], action.shape[:-1])
        observation = observation.expand(*batch, observation.shape[-1])
        action = action.expand(*batch, action.shape[-1]).to(observation.dtype)
        return self.module(torch.cat([observation, action], dim=-1))

    @property
    def scores_candidate_groups(self) -> bool:
        """True when :meth:`score_candidate_groups` can factorise the first layer (a
        :class:`QPosteriorMLP` with at least one hidden layer)."""
        return isinstance(self.module, QPosteriorMLP) and len(self.module.body) > 1

    def score_candidate_groups(self, groups):
        """(μ_Q, σ_Q, e) at every (s_i, a_in) of several groups in one pass of the hidden stack.

        ``groups``: a list of ``(observation [n_g, obs], actions [n_g, N_g, act])``. The first layer
        over concat(s, a) is W·[s; a] + b = (W_s s + b) + W_a a (exact), so the state part is
        computed once per row and broadcast over its N_g candidates; all groups' pairs then run
        through the remaining layers as one ``[Σ_g n_g N_g, H]`` batch. Returns one
        ``(loc [n_g, N_g], scale [n_g, N_g], emb [n_g, N_g, E])`` per group.
        """
        if not self.scores_candidate_groups:
            raise TypeError("score_candidate_groups needs a QPosteriorMLP with a hidden layer")
        net = self.module
        first = net.body[0]
        obs_dim = first.in_features - groups[0][1].shape[-1]
        w_s, w_a = first.weight[:, :obs_dim], first.weight[:, obs_dim:]
        pre, shapes = [], []
        with net._autocast(groups[0][0]):
            for observation, actions in groups:
                if self.standardizer is not None:
                    observation = self.standardizer(observation)
                if self.action_standardizer is not None:
                    actions = self.action_standardizer(actions)
                state_part = nn.functional.linear(observation, w_s, first.bias)  # [n, H1]
                action_part = nn.functional.linear(actions.to(observation.dtype), w_a)  # [n, N, H1]
                h = state_part.unsqueeze(-2) + action_part
                shapes.append(h.shape[:-1])
                pre.append(h.reshape(-1, h.shape[-1]))
        loc, scale, emb = net.head(net.hidden(torch.cat(pre) if len(pre) > 1 else pre[0]))
        sizes = [s.numel() for s in shapes]
        return [
            (l.reshape(shape), sc.reshape(shape), e.reshape(*shape, e.shape[-1]))
            for l, sc, e, shape in zip(loc.split(sizes), scale.split(sizes), emb.split(sizes), shapes)
        ]
