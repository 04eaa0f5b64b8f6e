"""Actor objective of a continuous-action apprentice against the QVIRL posterior (Eq. 11 as SAC's
actor loss): the policy maximises the risk-adjusted posterior score plus an entropy bonus."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives.common import LossModule

__all__ = ["PosteriorPolicyLoss"]


class PosteriorPolicyLoss(LossModule):
    r"""SAC-style actor loss against a frozen QVIRL posterior (Eq. 11)::

        loss_actor = mean_s [ β log π(a_s|s) − (μ_Q(s, a_s) − κ σ_Q(s, a_s)) ],   a_s = rsample π(·|s)
        loss_alpha = −mean_s [ log β · (log π(a_s|s) + H̄) ]                        (β = exp(log_alpha))

    The posterior's parameters are read detached: this loss trains the policy (and β) only, and the
    posterior's own :class:`~torchrl_qvirl.objectives.QVIRLLoss` can share one backward pass and one
    optimiser with it. κ = 0 gives the mean apprentice, κ = −Φ⁻¹(q) the q-quantile one
    (:func:`~torchrl_qvirl.modules.risk_coefficient`).

    Input: a TensorDict of states ``[B]`` with the policy's observation key, or the
    :class:`~torchrl_qvirl.data.QVIRLReplay` sample ``TensorDict(expert=[B_E], kl=[B_KL])``, in which
    case the states of every sub-TensorDict named in ``state_keys`` are used (expert and online
    states: the apprentice must act well where it goes, not only where the expert went).

    Args:
        actor_network: a :class:`~torchrl.modules.ProbabilisticActor` with a reparameterisable
            distribution (e.g. :func:`~torchrl_qvirl.modules.make_posterior_policy`).
        encoder: the continuous-action :class:`~torchrl_qvirl.modules.QVIRLEncoder` (not registered
            as a submodule: its parameters belong to the posterior's loss).

    Keyword Args:
        kappa: κ of Eq. 11 (default 0).
        alpha_init: initial entropy coefficient β (default 0.1).
        fixed_alpha: keep β at ``alpha_init`` (no ``loss_alpha``).
        target_entropy: H̄ of the β update; ``"auto"`` = −(action dims), SAC's default.
        state_keys: sub-TensorDicts whose states are scored (default ``("expert", "kl")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl import QVIRLEncoder
        >>> from torchrl_qvirl.modules import make_posterior_policy
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
        >>> encoder = QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16,))
        >>> loss = PosteriorPolicyLoss(make_posterior_policy(5, spec, num_cells=(16,)), encoder, kappa=1.28)
        >>> out = loss(TensorDict(observation=torch.randn(8, 5), batch_size=[8]))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            action: the action written by the policy and read by the encoder. Defaults to ``"action"``.
            q_loc, q_scale: the encoder's outputs. Default ``"q_loc"``, ``"q_scale"``.
        """

        action: NestedKey = "action"
        q_loc: NestedKey = "q_loc"
        q_scale: NestedKey = "q_scale"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_alpha", "alpha", "entropy", "score_mean", "q_loc_mean", "q_scale_mean"]

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        encoder: TensorDictModule,
        *,
        kappa: float = 0.0,
        alpha_init: float = 0.1,
        fixed_alpha: bool = False,
        target_entropy: float | str = "auto",
        state_keys: tuple[NestedKey, ...] = ("expert", "kl"),
    ):
        super().__init__()
        if not getattr(encoder, "continuous", False):
            raise ValueError("PosteriorPolicyLoss needs a continuous-action encoder (scoring (s, a) pairs)")
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(f"actor_network must be a probabilistic actor with get_dist, got {type(actor_network).__name__}")
        if kappa < 0:
            raise ValueError(f"kappa must be >= 0 (risk-averse or neutral), got {kappa}")
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be positive, got {alpha_init}")
        self.actor_network = actor_network
        self._encoder = [encoder]  # a reference, not a submodule: its parameters are not ours to train
        self.kappa = float(kappa)
        self.fixed_alpha = bool(fixed_alpha)
        log_alpha = torch.tensor(math.log(alpha_init))
        if self.fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.log_alpha = nn.Parameter(log_alpha)
        if target_entropy == "auto":
            spec = getattr(actor_network, "spec", None)
            action_spec = spec[self.tensor_keys.action] if spec is not None and self.tensor_keys.action in spec.keys(True) else None
            if action_spec is None:
                raise ValueError("target_entropy='auto' needs the actor's action spec; pass a number")
            target_entropy = -float(action_spec.shape[-1])
        self.target_entropy = float(target_entropy)
        self.state_keys = tuple(state_keys)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        return list(self.actor_network.in_keys)

    @property
    def encoder(self) -> TensorDictModule:
        return self._encoder[0]

    def _states(self, tensordict: TensorDictBase) -> TensorDictBase:
        in_keys = [k for k in self.actor_network.in_keys]
        parts = [tensordict.get(k) for k in self.state_keys if tensordict.get(k, default=None) is not None]
        if not parts:
            parts = [tensordict]
        states = [p.select(*in_keys, strict=False).reshape(-1) for p in parts]
        missing = [k for k in in_keys if k not in states[0].keys(True)]
        if missing:
            raise KeyError(f"PosteriorPolicyLoss: the state batch has no entry {missing[0]!r}")
        states = torch.cat(states) if len(states) > 1 else states[0]
        if states.numel() == 0:
            raise ValueError("PosteriorPolicyLoss: the state batch is empty")
        return states.copy()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        states = self._states(tensordict)
        dist = self.actor_network.get_dist(states)
        action, log_prob = rsample_and_log_prob(dist)
        if log_prob.shape != states.batch_size:
            log_prob = log_prob.reshape(states.batch_size)
        encoder = self.encoder
        scored = states.select(*[k for k in encoder.in_keys if k != keys.action]).set(keys.action, action)
        frozen = TensorDict.from_module(encoder).detach()
        with frozen.to_module(encoder):
            scored = encoder(scored)
        q_loc, q_scale = scored.get(keys.q_loc), scored.get(keys.q_scale)
        score = q_loc - self.kappa * q_scale
        alpha = self.log_alpha.exp()
        loss_actor = (alpha.detach() * log_prob - score).mean()
        if self.fixed_alpha:
            loss_alpha = torch.zeros((), device=log_prob.device)
        else:
            loss_alpha = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_alpha": loss_alpha,
                "alpha": alpha.detach(),
                "entropy": -log_prob.detach().mean(),
                "score_mean": score.detach().mean(),
                "q_loc_mean": q_loc.detach().mean(),
                "q_scale_mean": q_scale.detach().mean(),
            },
            batch_size=[],
        )
