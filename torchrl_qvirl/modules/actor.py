"""Apprentice policies from the Q posterior (Sec. 3.5, Eq. 11).

:class:`QVIRLActor` is the public entry: discrete encoders give a :class:`DiscreteQVIRLActor`
(a TorchRL :class:`~torchrl.modules.ProbabilisticActor` on :class:`QPosteriorThompson`),
continuous encoders a :class:`ContinuousQVIRLActor` (candidate actions scored by μ - κσ, App. B.3).
Both are greedy (Eq. 11) under ``ExplorationType.DETERMINISTIC``/``MODE``/``MEAN`` without reading
the global RNG, and explore under ``ExplorationType.RANDOM`` (a Thompson draw of the Q posterior,
resp. fresh uniform candidates).
"""
from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, OneHot, TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.tensordict_module.actors import ProbabilisticActor
from torchrl.modules.tensordict_module.sequence import SafeSequential

from torchrl_qvirl.modules.action_box import (action_box, canonical_action_space, check_boundary_prob, set_boundary_prob,
                                              uniform_box_actions)
from torchrl_qvirl.modules.distributions import OneHotQPosteriorThompson, QPosteriorThompson
from torchrl_qvirl.modules.encoder import QVIRLEncoder
from torchrl_qvirl.modules.kernels import RBFKernel

__all__ = ["ContinuousQVIRLActor", "DiscreteQVIRLActor", "QVIRLActor", "RiskAverseSelector", "risk_coefficient"]

RiskMode = Literal["mean", "lcb", "quantile", "cvar"]
_NORMAL = torch.distributions.Normal(0.0, 1.0)


def risk_coefficient(mode: RiskMode, kappa: float | None = None, quantile: float = 0.1) -> float:
    """κ such that the apprentice maximises μ_Q - κ σ_Q (Eq. 11).

    * ``mean``: κ = 0.
    * ``lcb``: κ as given.
    * ``quantile``: the q-quantile of N(μ, σ²) is μ + σ Φ⁻¹(q), so κ = -Φ⁻¹(q) (q = 0.1 → 1.2816).
    * ``cvar``: the lower-tail CVaR at level q of N(μ, σ²) is μ - σ φ(Φ⁻¹(q)) / q, so κ = φ(Φ⁻¹(q)) / q.

    Examples:
        >>> from torchrl_qvirl.modules import risk_coefficient
        >>> risk_coefficient("mean"), risk_coefficient("lcb", kappa=2.0)
        (0.0, 2.0)
        >>> round(risk_coefficient("quantile", quantile=0.1), 4)             # -Phi^-1(0.1)
        1.2816
        >>> round(risk_coefficient("cvar", quantile=0.1), 4)                 # phi(Phi^-1(0.1)) / 0.1
        1.755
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

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.modules import RiskAverseSelector
        >>> td = TensorDict(q_loc=torch.tensor([[1.0, 0.8]]), q_scale=torch.tensor([[0.5, 0.1]]), batch_size=[1])
        >>> RiskAverseSelector(kappa=0.0)(td.clone())["action"]              # the mean apprentice: argmax mu
        tensor([0])
        >>> out = RiskAverseSelector(kappa=1.0)(td.clone())                  # argmax mu - sigma = [0.5, 0.7]
        >>> out["action"], out["chosen_q_loc"]
        (tensor([1]), tensor([[0.8000]]))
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
        action_space = canonical_action_space(action_space) or "categorical"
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


class _RiskScore(TensorDictModuleBase):
    """Writes ``action_score = q_loc - κ q_scale`` ``[*B, A]`` (Eq. 11)."""

    def __init__(self, kappa: float, loc_key: NestedKey, scale_key: NestedKey, out_key: NestedKey = "action_score"):
        super().__init__()
        self.kappa = float(kappa)
        self.in_keys = [loc_key, scale_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, scale = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])
        tensordict.set(self.out_keys[0], loc - self.kappa * scale)
        return tensordict


def _is_random(default: ExplorationType) -> bool:
    """Whether the current exploration type (or ``default`` outside any context) is RANDOM."""
    return (exploration_type() or default) == ExplorationType.RANDOM


class _CandidateSelector(TensorDictModuleBase):
    """Continuous actions (App. B.3): score N candidates from a bounded spec by μ - κσ.

    Under ``ExplorationType.RANDOM`` the candidates (and proposal perturbations) are fresh uniform
    (Gaussian) draws from the global RNG at every call. Under every other type (DETERMINISTIC, MODE,
    MEAN, or ``default_interaction_type`` outside a context) they are a fixed set, drawn once at
    construction from a private ``torch.Generator`` seeded with ``candidate_seed``, stored as
    non-persistent buffers ``fixed_candidates [N, act]`` and ``fixed_proposal_noise [P, act]``
    (``.to(device)`` moves them; rebuilt from the seed, so not in the state dict), and shared by all
    states: the deterministic policy is a function of the state alone.
    """

    def __init__(self, encoder: QVIRLEncoder, spec: Bounded, kappa: float, num_candidates: int, action_key,
                 proposal=None, num_proposals: int = 0, proposal_noise: float = 0.1, candidate_seed: int = 0,
                 default_interaction_type: ExplorationType = ExplorationType.DETERMINISTIC,
                 boundary_prob: float = 0.0):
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
        self.candidate_seed = int(candidate_seed)
        self.default_interaction_type = ExplorationType(default_interaction_type)
        set_boundary_prob(self, "boundary_prob", boundary_prob, low)
        gen = torch.Generator(device="cpu").manual_seed(self.candidate_seed)
        prob = self.boundary_prob.cpu() if isinstance(self.boundary_prob, torch.Tensor) else self.boundary_prob
        fixed = uniform_box_actions(low.cpu(), high.cpu(), (), num_candidates, generator=gen, boundary_prob=prob)
        noise = torch.randn(self.num_proposals, low.shape[-1], generator=gen)
        self.register_buffer("fixed_candidates", fixed.to(low.device), persistent=False)
        self.register_buffer("fixed_proposal_noise", noise.to(low.device), persistent=False)
        obs_keys = [k for k in encoder.in_keys if k != action_key]
        if proposal is not None:
            obs_keys += [k for k in proposal.in_keys if k not in obs_keys]
        self.in_keys = obs_keys
        self.out_keys = [action_key, "chosen_q_loc", "chosen_q_scale"]
        self.spec = Composite({key: None for key in self.out_keys})
        self.spec[action_key] = spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        low, high = self.action_low, self.action_high
        act = low.shape[-1]
        random = _is_random(self.default_interaction_type)
        if random:
            candidates = uniform_box_actions(low, high, batch, self.num_candidates, boundary_prob=self.boundary_prob)
        else:
            candidates = self.fixed_candidates.expand(*batch, self.num_candidates, act)
        if self.proposal is not None and self.num_proposals:
            # App. B.3's suggested improvement: part of the candidates around a policy's proposal.
            proposed = self.proposal(tensordict.select(*self.proposal.in_keys).clone(False)).get(self.action_key)
            if random:
                std_noise = torch.randn(*batch, self.num_proposals, act, device=low.device)
            else:
                std_noise = self.fixed_proposal_noise.expand(*batch, self.num_proposals, act)
            noise = self.proposal_noise * 0.5 * (high - low) * std_noise
            near = torch.minimum(torch.maximum(proposed.unsqueeze(len(batch)) + noise, low), high)
            near[..., :1, :] = proposed.unsqueeze(len(batch))  # the proposal itself is a candidate
            candidates = torch.cat([near, candidates[..., self.num_proposals:, :]], -2)
        loc, scale = self._score(tensordict, candidates)
        index = (loc - self.kappa * scale).argmax(-1, keepdim=True)  # [*B, 1]
        pick = index.unsqueeze(-1).expand(*batch, 1, candidates.shape[-1])
        tensordict.set(self.action_key, candidates.gather(-2, pick).squeeze(-2))
        tensordict.set("chosen_q_loc", loc.gather(-1, index))
        tensordict.set("chosen_q_scale", scale.gather(-1, index))
        return tensordict


    def _score(self, tensordict: TensorDictBase, candidates: torch.Tensor):
        """(μ_Q, σ_Q) ``[*B, N]`` at the candidates ``[*B, N, act]``: one grouped pass with the first
        layer factorised for a :meth:`QVIRLEncoder.mlp` encoder, else the encoder on an expanded
        TensorDict."""
        batch = tensordict.batch_size
        module = getattr(self.encoder, "module", None)
        obs_keys = [k for k in self.encoder.in_keys if k != self.action_key]
        if getattr(module, "scores_candidate_groups", False) and len(obs_keys) == 1:
            obs = tensordict.get(obs_keys[0])
            flat = candidates.reshape(-1, *candidates.shape[-2:])
            loc, scale, _ = module.score_candidate_groups([(obs.reshape(flat.shape[0], obs.shape[-1]), flat)])[0]
            return loc.reshape(*batch, -1), scale.reshape(*batch, -1)
        td = tensordict.select(*self.in_keys).unsqueeze(-1).expand(*batch, self.num_candidates).clone(False)
        td.set(self.action_key, candidates)
        td = self.encoder(td)
        return td.get(self.encoder.out_keys[0]), td.get(self.encoder.out_keys[1])


def _discrete_space(spec: TensorSpec | None, action_space: str | None) -> str:
    action_space = canonical_action_space(action_space)
    if spec is not None:
        if isinstance(spec, OneHot):
            space = "one_hot"
        elif isinstance(spec, Categorical):
            space = "categorical"
        else:
            raise ValueError(f"discrete QVIRLActor needs a Categorical or OneHot spec, got {type(spec).__name__}")
        if action_space is not None and action_space != space:
            raise ValueError(f"action_space={action_space!r} contradicts the {type(spec).__name__} spec")
        return space
    return "categorical" if action_space is None else action_space


class QVIRLActor:
    """A TorchRL actor acting on the QVIRL posterior: argmax_a μ_Q(s, a) - κ σ_Q(s, a) (Eq. 11).

    The single public entry for both action types: ``QVIRLActor(encoder, ...)`` returns a
    :class:`DiscreteQVIRLActor` for a discrete encoder and a :class:`ContinuousQVIRLActor` for a
    continuous one (``encoder.continuous``); both are instances of ``QVIRLActor``. Two classes because
    only the discrete actor is a distribution over actions computable from the encoder's output
    (μ_Q, σ_Q, e over all A actions), hence a :class:`~torchrl.modules.ProbabilisticActor`; the
    continuous actor must run the encoder on candidate actions it chooses itself, which does not fit
    the module → distribution-parameters → sample structure, so it stays a ``SafeSequential``.

    Interaction types (``torchrl.envs.utils.set_exploration_type``; outside a context,
    ``default_interaction_type``, DETERMINISTIC unless given):

    * DETERMINISTIC / MODE / MEAN: argmax μ - κσ (Eq. 11) over all actions (discrete) or over a
      fixed candidate set drawn once from a private generator (continuous); never reads the global
      RNG, so evaluation does not depend on the seed.
    * RANDOM (TorchRL collectors' default): discrete, a Thompson draw (Q ~ N(μ, σσᵀ ⊙ K) over the
      actions with the kernel correlations, then argmax; see :class:`QPosteriorThompson`);
      continuous, argmax μ - κσ over fresh uniform candidates.

    Usable in collectors, with exploration modules, and as the policy of :meth:`EnvBase.rollout`.

    Args:
        encoder: a :class:`QVIRLEncoder`.

    Keyword Args:
        mode: ``"mean"`` (κ = 0), ``"lcb"`` (κ given), ``"quantile"`` (κ = -Φ⁻¹(q)) or ``"cvar"``
            (κ = φ(Φ⁻¹(q))/q, Gaussian lower-tail CVaR). See :func:`risk_coefficient`.
        kappa, quantile: as above (q defaults to 0.1, the paper's risk-averse apprentice).
        spec: the action spec. Discrete: ``Categorical`` or ``OneHot`` (sets the action space and the
            action dtype); continuous encoders need a ``Bounded`` spec to draw candidates from.
        action_space: discrete only, ``"categorical"`` or ``"one_hot"`` when no spec is given.
        action_key: where the action is written (default ``"action"``).
        default_interaction_type: the interaction type outside any ``set_exploration_type`` block
            (default DETERMINISTIC, as TorchRL's ``ProbabilisticActor``).
        kernel: discrete only, the correlation kernel of the Thompson draws (default
            :class:`RBFKernel` ℓ = 1, the ``QVIRLLoss`` default; pass ``loss.kernel`` otherwise).
        generator: discrete only, an RNG for the Thompson draws instead of the global one (as
            ``ProbabilisticActor(generator=...)``).
        num_candidates: continuous only (ignored for discrete encoders); the paper samples 100.
        proposal, num_proposals, proposal_noise: continuous only, optional (App. B.3 suggests it):
            a deterministic policy module (e.g. a BC actor) writing ``action``; ``num_proposals``
            of the ``num_candidates`` are its action and Gaussian perturbations of it (std
            ``proposal_noise`` × half the box width, clipped), the rest stay uniform.
        candidate_seed: continuous only, seed of the private generator of the fixed candidates.
        boundary_prob: continuous only, the share of candidate coordinates on the box's faces
            (default 0: uniform; see :func:`~torchrl_qvirl.modules.action_box.uniform_box_actions`).

    Outputs: the encoder's ``q_loc``, ``q_scale``, ``q_embedding``; ``action`` (categorical ``[*B]``,
    one-hot ``[*B, A]`` or continuous ``[*B, act]``); ``chosen_q_loc``, ``chosen_q_scale`` ``[*B, 1]``
    (the posterior of the chosen action); discrete also ``action_score = μ - κσ`` ``[*B, A]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_qvirl import DiscreteQVIRLActor, QVIRLActor, QVIRLEncoder
        >>> actor = QVIRLActor(QVIRLEncoder.mlp(4, 2), mode="quantile", spec=OneHot(2, dtype=torch.int64))
        >>> isinstance(actor, DiscreteQVIRLActor), isinstance(actor, QVIRLActor)
        (True, True)
        >>> td = TensorDict(observation=torch.randn(8, 4), batch_size=[8])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     out = actor(td.clone())                        # argmax μ - κσ
        >>> torch.equal(out["action"].argmax(-1), out["action_score"].argmax(-1))
        True
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     explore = actor(td.clone())["action"]         # Thompson draws
        >>> explore.shape
        torch.Size([8, 2])
    """

    def __new__(cls, encoder=None, *args, **kwargs):
        if cls is QVIRLActor:
            cls = ContinuousQVIRLActor if getattr(encoder, "continuous", False) else DiscreteQVIRLActor
        return super().__new__(cls, encoder, *args, **kwargs)

    mode: str
    kappa: float


class DiscreteQVIRLActor(QVIRLActor, ProbabilisticActor):
    """The discrete QVIRL apprentice: a :class:`~torchrl.modules.ProbabilisticActor` on
    :class:`QPosteriorThompson` (categorical) or :class:`OneHotQPosteriorThompson` (one-hot).

    ``module`` is the encoder followed by the ``action_score`` writer; the distribution reads
    ``q_loc [*B, A]``, ``q_scale [*B, A]``, ``q_embedding [*B, A, E]`` (:meth:`get_dist` returns it).
    DETERMINISTIC/MODE/MEAN give argmax μ - κσ (Eq. 11), RANDOM a Thompson draw. After sampling,
    ``chosen_q_loc``/``chosen_q_scale`` ``[*B, 1]`` of the written action are added (not listed in
    ``out_keys``, which TorchRL derives from the sampled keys). Arguments: see :class:`QVIRLActor`;
    ``num_candidates`` is accepted and ignored, the proposal arguments are refused.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_qvirl import DiscreteQVIRLActor, QPosteriorThompson, QVIRLEncoder
        >>> actor = DiscreteQVIRLActor(QVIRLEncoder.mlp(4, 3), mode="lcb", kappa=1.0)
        >>> td = actor(TensorDict(observation=torch.randn(5, 4), batch_size=[5]))
        >>> td["action"].shape, td["chosen_q_loc"].shape
        (torch.Size([5]), torch.Size([5, 1]))
        >>> isinstance(actor.get_dist(td), QPosteriorThompson)
        True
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
        action_key: NestedKey = "action",
        default_interaction_type: ExplorationType = ExplorationType.DETERMINISTIC,
        kernel: nn.Module | None = None,
        generator: torch.Generator | int | None = None,
        num_candidates: int | None = None,
        proposal=None,
        num_proposals: int = 0,
        proposal_noise: float = 0.1,
    ):
        if getattr(encoder, "continuous", False):
            raise ValueError("DiscreteQVIRLActor needs a discrete encoder; use QVIRLActor or ContinuousQVIRLActor")
        if proposal is not None or num_proposals:
            raise ValueError("proposal/num_proposals are for continuous actions; a discrete actor scores all actions")
        coef = risk_coefficient(mode, kappa, quantile)
        if isinstance(spec, Composite):
            spec = spec[action_key]
        space = _discrete_space(spec, action_space)
        loc_key, scale_key, emb_key = encoder.out_keys[:3]
        kernel = kernel if kernel is not None else RBFKernel()
        super().__init__(
            SafeSequential(encoder, _RiskScore(coef, loc_key, scale_key)),
            in_keys={"loc": loc_key, "scale": scale_key, "embedding": emb_key},
            out_keys=[action_key],
            spec=spec,
            distribution_class=OneHotQPosteriorThompson if space == "one_hot" else QPosteriorThompson,
            distribution_kwargs={"kernel": kernel, "kappa": coef, "dtype": spec.dtype if spec is not None else None},
            default_interaction_type=default_interaction_type,
            generator=generator,
        )
        self.kernel = kernel  # a submodule, so .to(device) moves it; the distribution shares it
        self.action_space = space
        self.action_key = action_key
        self._q_keys = (loc_key, scale_key)
        self.mode = mode
        self.kappa = coef

    @property
    def encoder(self) -> QVIRLEncoder:
        return self.module[0][0]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs):
        out = super().forward(tensordict, tensordict_out, **kwargs)
        action = out.get(self.action_key, None)
        loc, scale = out.get(self._q_keys[0], None), out.get(self._q_keys[1], None)
        if action is not None and loc is not None and scale is not None:
            index = (action.long().argmax(-1) if self.action_space == "one_hot" else action.long()).unsqueeze(-1)
            out.set("chosen_q_loc", loc.gather(-1, index))
            out.set("chosen_q_scale", scale.gather(-1, index))
        return out


class ContinuousQVIRLActor(QVIRLActor, SafeSequential):
    """The continuous QVIRL apprentice (App. B.3): argmax μ - κσ over candidate actions.

    A ``SafeSequential`` around the candidate scorer (``actor.module[0]``, whose ``encoder`` is the
    QVIRL encoder). Under RANDOM the ``num_candidates`` candidates are fresh uniform draws from the
    ``Bounded`` spec's box at every call; under DETERMINISTIC/MODE/MEAN (and outside a context with
    the default ``default_interaction_type``) they are a fixed set drawn once at construction from
    ``torch.Generator().manual_seed(candidate_seed)`` (a buffer: ``.to(device)`` moves it), so
    evaluation does not depend on the global RNG and construction does not consume it.
    ``boundary_prob``: candidates with atoms on the box's faces, as the loss's
    ``contrast_boundary_prob`` (:func:`~torchrl_qvirl.modules.action_box.uniform_box_actions`).
    Other arguments: see :class:`QVIRLActor`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_qvirl import ContinuousQVIRLActor, QVIRLEncoder
        >>> enc = QVIRLEncoder.mlp(3, None, action_dim=1)
        >>> actor = ContinuousQVIRLActor(enc, mode="lcb", kappa=1.0, spec=Bounded(-2.0, 2.0, shape=(1,)),
        ...                              num_candidates=32)
        >>> td = TensorDict(observation=torch.randn(4, 3), batch_size=[4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     a, b = actor(td.clone())["action"], actor(td.clone())["action"]
        >>> torch.equal(a, b)
        True
        >>> actor.module[0].fixed_candidates.shape
        torch.Size([32, 1])
    """

    def __init__(
        self,
        encoder: QVIRLEncoder,
        *,
        mode: RiskMode = "mean",
        kappa: float | None = None,
        quantile: float = 0.1,
        spec: TensorSpec | None = None,
        action_space: str | None = None,
        action_key: NestedKey = "action",
        default_interaction_type: ExplorationType = ExplorationType.DETERMINISTIC,
        num_candidates: int = 100,
        proposal=None,
        num_proposals: int = 0,
        proposal_noise: float = 0.1,
        candidate_seed: int = 0,
        boundary_prob: float | torch.Tensor = 0.0,
    ):
        coef = risk_coefficient(mode, kappa, quantile)
        boundary_prob = check_boundary_prob(boundary_prob)  # before the spec checks: a bad value is named first
        if isinstance(spec, Composite):
            spec = spec[action_key]
        if not getattr(encoder, "continuous", False):
            raise ValueError("ContinuousQVIRLActor needs a continuous encoder; use QVIRLActor or DiscreteQVIRLActor")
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
        selector = _CandidateSelector(encoder, spec, coef, num_candidates, action_key, proposal, num_proposals,
                                      proposal_noise, candidate_seed, default_interaction_type, boundary_prob)
        super().__init__(selector)
        self.mode = mode
        self.kappa = coef

    @property
    def encoder(self) -> QVIRLEncoder:
        return self.module[0].encoder
