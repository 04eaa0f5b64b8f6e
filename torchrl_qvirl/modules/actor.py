"""Apprentice policies from the Q posterior (Sec. 3.5, Eq. 11)."""
from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, OneHot, TensorSpec
from torchrl.modules.tensordict_module.sequence import SafeSequential

from torchrl_qvirl.modules.action_box import action_box, uniform_box_actions
from torchrl_qvirl.modules.encoder import QVIRLEncoder

__all__ = ["QVIRLActor", "RiskAverseSelector", "risk_coefficient"]

RiskMode = Literal["mean", "lcb", "quantile", "cvar"]
_NORMAL = torch.distributions.Normal(0.0, 1.0)


def risk_coefficient(mode: RiskMode, kappa: float | None = None, quantile: float = 0.1) -> float:
    """κ such that the apprentice maximises μ_Q - κ σ_Q (Eq. 11).

    * ``mean``: κ = 0.
    * ``lcb``: κ as given.
    * ``quantile``: the q-quantile of N(μ, σ²) is μ + σ Φ⁻¹(q), so κ = -Φ⁻¹(q) (q = 0.1 → 1.2816).
    * ``cvar``: the lower-tail CVaR at level q of N(μ, σ²) is μ - σ φ(Φ⁻¹(q)) / q, so κ = φ(Φ⁻¹(q)) / q.
    """
    if mode == "mean":
        return 0.0
    if mode == "lcb":
        if kappa is None:
            raise ValueError("mode='lcb' needs kappa")
        return float(kappa)
    if mode in ("quantile", "cvar"):
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"quantile must be in (0, 1), got {quantile}")
        z = _NORMAL.icdf(torch.tensor(quantile, dtype=torch.float64)).item()
        if mode == "quantile":
            return -z
        return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / quantile
    raise ValueError(f"mode must be one of mean, lcb, quantile, cvar; got {mode!r}")


class RiskAverseSelector(TensorDictModuleBase):
    """Pick argmax_a μ_Q(s, a) - κ σ_Q(s, a) over the action dimension of ``q_loc``/``q_scale``.

    Reads ``q_loc``, ``q_scale`` ``[*B, A]``; writes ``action`` (categorical ``[*B]`` or one-hot
    ``[*B, A]``), ``action_score [*B, A]``, ``chosen_q_loc [*B, 1]``, ``chosen_q_scale [*B, 1]``.
    """

    def __init__(
        self,
        kappa: float,
        *,
        action_space: Literal["categorical", "one_hot"] = "categorical",
        q_loc_key: NestedKey = "q_loc",
        q_scale_key: NestedKey = "q_scale",
        action_key: NestedKey = "action",
        spec: TensorSpec | None = None,
    ):
        super().__init__()
        if action_space not in ("categorical", "one_hot"):
            raise ValueError(f"action_space must be 'categorical' or 'one_hot', got {action_space!r}")
        self.kappa = float(kappa)
        self.action_space = action_space
        self.action_key = action_key
        self.in_keys = [q_loc_key, q_scale_key]
        self.out_keys = [action_key, "action_score", "chosen_q_loc", "chosen_q_scale"]
        self.spec = Composite({key: None for key in self.out_keys})
        self.action_dtype = None
        if spec is not None:
            self.spec[action_key] = spec
            self.action_dtype = spec.dtype

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.in_keys[0])
        scale = tensordict.get(self.in_keys[1])
        score = loc - self.kappa * scale
        index = score.argmax(-1)
        take = lambda x: x.gather(-1, index.unsqueeze(-1))  # noqa: E731
        if self.action_space == "one_hot":
            action = torch.nn.functional.one_hot(index, loc.shape[-1])
            if self.action_dtype is not None:
                action = action.to(self.action_dtype)
        else:
            action = index
        tensordict.set(self.action_key, action)
        tensordict.set("action_score", score)
        tensordict.set("chosen_q_loc", take(loc))
        tensordict.set("chosen_q_scale", take(scale))
        return tensordict


class _CandidateSelector(TensorDictModuleBase):
    """Continuous actions (App. B.3): score N uniform candidates from a bounded spec by μ - κσ."""

    def __init__(self, encoder: QVIRLEncoder, spec: Bounded, kappa: float, num_candidates: int, action_key,
                 proposal=None, num_proposals: int = 0, proposal_noise: float = 0.1):
        super().__init__()
        self.encoder = encoder
        self.action_spec = spec
        low, high = action_box(spec)  # validated once, not at every step
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.kappa = float(kappa)
        self.num_candidates = num_candidates
        self.action_key = action_key
        self.proposal, self.num_proposals, self.proposal_noise = proposal, int(num_proposals), float(proposal_noise)
        obs_keys = [k for k in encoder.in_keys if k != action_key]
        if proposal is not None:
            obs_keys += [k for k in proposal.in_keys if k not in obs_keys]
        self.in_keys = obs_keys
        self.out_keys = [action_key, "chosen_q_loc", "chosen_q_scale"]
        self.spec = Composite({key: None for key in self.out_keys})
        self.spec[action_key] = spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        candidates = uniform_box_actions(self.action_low, self.action_high, batch, self.num_candidates)
        low, high = self.action_low, self.action_high
        event = candidates.shape[len(batch) + 1:]
        if self.proposal is not None and self.num_proposals:
            # App. B.3's suggested improvement: part of the candidates around a policy's proposal.
            proposed = self.proposal(tensordict.select(*self.proposal.in_keys).clone(False)).get(self.action_key)
            noise = self.proposal_noise * 0.5 * (high - low) * torch.randn(*batch, self.num_proposals, *event,
                                                                          device=low.device)
            near = torch.minimum(torch.maximum(proposed.unsqueeze(len(batch)) + noise, low), high)
            near[..., :1, :] = proposed.unsqueeze(len(batch))  # the proposal itself is a candidate
            candidates = torch.cat([near, candidates[..., self.num_proposals:, :]], -2)
        td = tensordict.select(*self.in_keys).unsqueeze(-1).expand(*batch, self.num_candidates).clone(False)
        td.set(self.action_key, candidates)
        td = self.encoder(td)
        loc, scale = td.get(self.encoder.out_keys[0]), td.get(self.encoder.out_keys[1])
        index = (loc - self.kappa * scale).argmax(-1, keepdim=True)  # [*B, 1]
        pick = index.unsqueeze(-1).expand(*batch, 1, candidates.shape[-1])
        tensordict.set(self.action_key, candidates.gather(-2, pick).squeeze(-2))
        tensordict.set("chosen_q_loc", loc.gather(-1, index))
        tensordict.set("chosen_q_scale", scale.gather(-1, index))
        return tensordict


class QVIRLActor(SafeSequential):
    """A TorchRL actor acting on the QVIRL posterior: argmax_a μ_Q(s, a) - κ σ_Q(s, a) (Eq. 11).

    Deterministic, like :class:`~torchrl.modules.QValueActor`: usable in collectors, with
    exploration modules, and as the policy of :meth:`EnvBase.rollout`.

    Args:
        encoder: a :class:`QVIRLEncoder`.

    Keyword Args:
        mode: ``"mean"`` (κ = 0), ``"lcb"`` (κ given), ``"quantile"`` (κ = -Φ⁻¹(q)) or ``"cvar"``
            (κ = φ(Φ⁻¹(q))/q, Gaussian lower-tail CVaR). See :func:`risk_coefficient`.
        kappa, quantile: as above (q defaults to 0.1, the paper's risk-averse apprentice).
        spec: the action spec. Discrete: ``Categorical`` or ``OneHot`` (sets the action space);
            continuous encoders need a ``Bounded`` spec to draw ``num_candidates`` actions from.
        action_space: ``"categorical"`` or ``"one_hot"`` when no spec is given.
        num_candidates: continuous actions only; the paper samples 100.
        proposal, num_proposals, proposal_noise: continuous only, optional (App. B.3 suggests it):
            a deterministic policy module (e.g. a BC actor) writing ``action``; ``num_proposals``
            of the ``num_candidates`` are its action and Gaussian perturbations of it (std
            ``proposal_noise`` × half the box width, clipped), the rest stay uniform.
    """

    def __init__(
        self,
        encoder: QVIRLEncoder,
        *,
        mode: RiskMode = "mean",
        kappa: float | None = None,
        quantile: float = 0.1,
        spec: TensorSpec | None = None,
        action_space: Literal["categorical", "one_hot"] | None = None,
        num_candidates: int = 100,
        action_key: NestedKey = "action",
        proposal=None,
        num_proposals: int = 0,
        proposal_noise: float = 0.1,
    ):
        coef = risk_coefficient(mode, kappa, quantile)
        if isinstance(spec, Composite):
            spec = spec[action_key]
        if getattr(encoder, "continuous", False):
            if not isinstance(spec, Bounded):
                raise ValueError("a continuous-action QVIRLActor needs a Bounded action spec to sample candidates")
            if num_candidates < 1:
                raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
            if not 0 <= num_proposals <= num_candidates:
                raise ValueError(f"num_proposals must be in [0, num_candidates={num_candidates}], got {num_proposals}")
            if num_proposals and proposal is None:
                raise ValueError("num_proposals > 0 needs a proposal module")
            if proposal_noise < 0:
                raise ValueError(f"proposal_noise must be >= 0, got {proposal_noise}")
            selector = _CandidateSelector(encoder, spec, coef, num_candidates, action_key,
                                          proposal, num_proposals, proposal_noise)
            super().__init__(selector)
        else:
            if spec is not None:
                if isinstance(spec, OneHot):
                    space = "one_hot"
                elif isinstance(spec, Categorical):
                    space = "categorical"
                else:
                    raise ValueError(f"discrete QVIRLActor needs a Categorical or OneHot spec, got {type(spec).__name__}")
                if action_space is not None and action_space != space:
                    raise ValueError(f"action_space={action_space!r} contradicts the {type(spec).__name__} spec")
                action_space = space
            selector = RiskAverseSelector(
                coef, action_space=action_space or "categorical", action_key=action_key, spec=spec
            )
            super().__init__(encoder, selector)
        self.mode = mode
        self.kappa = coef
