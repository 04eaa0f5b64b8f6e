"""QVIRL loss: the negative ELBO of Eq. 4/10 over TensorDicts."""
from __future__ import annotations

import copy

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives.common import LossModule

from torchrl_qvirl.functional import gaussian_kl, meanfield_log_prob_at
from torchrl_qvirl.modules.action_box import action_box, canonical_action_space, scores_state_action_pairs, set_boundary_prob
from torchrl_qvirl.modules.kernels import RBFKernel
from torchrl_qvirl.objectives.continuous_candidates import ContinuousCandidatesMixin
from torchrl_qvirl.objectives.contrast_actions import ContrastActions
from torchrl_qvirl.objectives.conventions import LossConventionsMixin, under_sampling_mode, unique_keys
from torchrl_qvirl.objectives.entries import get_entry as _get
from torchrl_qvirl.objectives.inferred_alpha import ALPHA_DEFAULTS, ALPHA_INIT_SCALE, InferredAlphaMixin, _check_alpha
from torchrl_qvirl.objectives.reward_terms import KERNEL_NUGGET, RewardTermsMixin

__all__ = ["QVIRLLoss", "PriorValue", "KERNEL_NUGGET"]

#: A prior moment: a number, a tensor broadcastable to the KL points, or a callable mapping the
#: KL-point TensorDict (with observation and action entries) to a ``[*B]`` tensor.
PriorValue = float | torch.Tensor | Callable[[TensorDictBase], torch.Tensor]

# A discrete-action loss's sampled-set attributes: ContrastActions' defaults (nothing is drawn).
_DISCRETE = SimpleNamespace(**{f.name: f.default for f in fields(ContrastActions) if f.name != "action_spec"})


class QVIRLLoss(LossConventionsMixin, RewardTermsMixin, ContinuousCandidatesMixin, InferredAlphaMixin, LossModule):
    r"""Negative ELBO of Q-based Variational IRL (Eq. 4, 10; Eq. 15 for sampled transitions).

    The ELBO over a demonstration set D (size N_E) and a KL set D_KL (size N_KL) is::

        ELBO = Σ_{(s,a)∈D} log p(a|s)  -  Σ_{(s,a)∈D_KL} KL( N(μ_R, σ_R²) || p(R(s,a)) )

    with log p(a|s) from Eq. 9 and the reward moments from Lemma 1 (transition form, Eq. 15, or
    known dynamics when ``transition`` is given). Minibatch estimates are unbiased:
    ``loss_likelihood = -mean_batch log p(a|s)`` and ``loss_kl = (N_KL / N_E) · mean_batch KL``,
    so ``loss_likelihood + loss_kl = -ELBO / N_E``.

    Input TensorDict (keys configurable with :meth:`set_keys`):

    * ``"expert"``: expert transitions ``[B_E]`` (``observation``, ``action``, ``("next", ...)``).
      A TensorDict without an ``"expert"`` entry is itself taken as the expert batch.
    * ``"kl"`` (optional): KL transitions ``[B_KL]`` (any mix of expert, unlabelled and online
      transitions; only the state, action, next state and ``terminated`` are read). Absent or empty:
      the KL runs over the expert batch (strictly-batch setting, App. B.1). An optional
      ``"kl_weight"`` entry gives per-row importance weights w_i with Σ_i w_i KL_i an unbiased
      estimate of the KL sum (as written by a mixing replay buffer); it replaces N_KL / B_KL.

    With known dynamics (``transition`` [S, A, S], ``terminal`` [S], ``state_observations``
    ``[S, *obs]``), the KL runs exactly over every (s, a) of the finite MDP (Eq. 10) and the ``"kl"``
    entry is ignored.

    Args:
        encoder: a :class:`~torchrl_qvirl.modules.QVIRLEncoder` (discrete actions) writing
            ``q_loc [*B, A]``, ``q_scale [*B, A]``, ``q_embedding [*B, A, E]``.

    Keyword Args:
        kernel: correlation kernel over embeddings (default :class:`RBFKernel` ℓ = 1).
        alpha: Boltzmann rationality α of Eq. 9 (default 1), or ``"learn"`` to infer it (Sec. 5.1's
            "use Bayesian inference to infer also the rationality parameter"). With ``"learn"`` α gets
            a log-normal variational posterior q(α) = LogNormal(m, s²) (learnable ``log_alpha_loc`` = m
            and ``log_alpha_log_scale`` = log s, both ``[]``), trained jointly with the Q posterior
            on the ELBO::

                ELBO = E_q(α)[ Σ_D log p(a|s; α) ] - KL_R - KL( q(α) || p(α) ),  p(α) = LogNormal(m_0, s_0²)

            Each forward draws one α = exp(m + s·ε), ε ~ N(0, 1) (reparameterised, the same α for
            the whole batch) into Eq. 9, and adds ``loss_alpha_kl = KL(q(α) || p(α)) / N_E`` (closed
            form: the Gaussian KL of log α), so that ``loss_likelihood + loss_kl + loss_alpha_kl``
            is an unbiased estimate of -ELBO / N_E. Diagnostics (detached, ``[]``): ``alpha_mean``
            = E_q[α] = exp(m + s²/2) and ``alpha_log_scale`` = log s; :meth:`alpha_posterior` and
            :meth:`alpha_interval` read q(α). Identifiability: α multiplies Q in Eq. 9, so α and the
            scale of Q (hence of R) trade off exactly in the likelihood (α·Q = (cα)·(Q/c)); only the
            reward prior N(loc, scale²), which pins the reward scale, and p(α) make α identifiable, so
            q(α) is only as meaningful as the reward prior's scale.
        alpha_prior_loc, alpha_prior_scale: m_0 and s_0 > 0 of p(α) (default 0 and 1: median α = 1,
            90 % prior mass in [0.19, 5.2]); ``alpha="learn"`` only.
        alpha_init: initial median exp(m) > 0 of q(α) (default 1; s starts at 0.1);
            ``alpha="learn"`` only.
        gamma: discount γ (default 0.99).
        prior_loc, prior_scale: reward prior N(loc, scale²) per KL point (default N(0, 1)); see
            :data:`PriorValue`.
        prior_covariance: for ``kl="full"`` only, a callable mapping the KL-point TensorDict
            ``[N]`` to an ``[N, N]`` prior covariance (default ``diag(prior_scale²)``).
        kl: ``"meanfield"`` (Eq. 10) or ``"full"`` (joint Gaussian KL over the batch, or over all
            S·A pairs with known dynamics). With sampled transitions the full KL of a minibatch is
            scaled like the mean-field one; this ignores the correlations across minibatches.
        num_expert: N_E, the number of demonstration transitions (``None``: the expert batch is the
            whole set).
        num_kl: N_KL, the size of the KL set (``None``: the KL batch is the whole set).
        action_space: ``"categorical"`` (integer ``[*B]`` or ``[*B, 1]``) or ``"one_hot"``
            (``[*B, A]``); ``None`` infers it from the action's shape.
        transition, terminal, state_observations: known finite dynamics (see above).
        contrast: continuous actions (App. B.3), required for an encoder over (s, a) pairs: a
            :class:`~torchrl_qvirl.objectives.ContrastActions` holding the ``Bounded`` action box and
            the sampled action sets that stand in for "every action": Eq. 9 over the expert action
            plus ``num_contrast_actions`` contrast actions (the paper uses 100), Eq. 6's next-state
            argmax over ``num_next_candidates`` candidates, optionally Eq. 10's KL at
            ``kl_contrast_actions`` sampled actions per KL row (their next states recorded or
            simulated), a ``proposal`` policy and face atoms (``contrast_boundary_prob``); see its
            fields. ``None`` (default): discrete actions (Eq. 9 over all of them).
        reduction: ``"mean"`` (default): ``loss_likelihood + loss_kl = -ELBO / N_E``; ``"sum"``: both
            times B_E (−ELBO's minibatch estimate over B_E rows); ``"none"``: ``loss_likelihood [B_E]``
            and ``loss_kl [B_KL]`` (``[S·A]`` with known dynamics), the per-row terms whose sums are
            ``"sum"``'s (mean-field KL only). ``loss_alpha_kl`` stays one term.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.99, num_expert=1000)
        >>> n = 8
        >>> expert = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)),
        ...                     next=TensorDict(observation=torch.randn(n, 4),
        ...                                     terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        ...                     batch_size=[n])
        >>> out = loss(expert)                      # strictly batch: the KL runs over the expert batch
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_kl', 'loss_likelihood']
        >>> (out["loss_likelihood"] + out["loss_kl"]).backward()    # -ELBO / N_E
        >>> out["expert_accuracy"].requires_grad                      # diagnostics are detached
        False
        >>> inferred = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), alpha="learn", num_expert=1000)
        >>> out = inferred(expert)                  # one draw α ~ q(α) in Eq. 9, plus KL(q(α) || p(α))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_alpha_kl', 'loss_kl', 'loss_likelihood']
        >>> round(float(inferred.alpha_posterior().mean), 4)       # q(α) starts at LogNormal(0, 0.1²)
        1.005
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl import ContrastActions
        >>> box = Bounded(low=-1.0, high=1.0, shape=(2,))          # continuous actions: an encoder over (s, a)
        >>> continuous = QVIRLLoss(QVIRLEncoder.mlp(4, None, action_dim=2, num_cells=(16,)),
        ...                        contrast=ContrastActions(action_spec=box, num_contrast_actions=32))
        >>> continuous.num_next_candidates                         # Eq. 6's argmax over as many draws
        32
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            expert: sub-TensorDict of expert transitions. Defaults to ``"expert"``.
            kl: sub-TensorDict of KL transitions. Defaults to ``"kl"``.
            kl_weight: optional per-row weight inside the KL batch. Defaults to ``"kl_weight"``.
            action: the taken action. Defaults to ``"action"``.
            terminated: the termination flag, read under ``"next"``. Defaults to ``"terminated"``.
            q_loc, q_scale, q_embedding: the encoder's outputs.
        """

        expert: NestedKey = "expert"
        kl: NestedKey = "kl"
        kl_weight: NestedKey = "kl_weight"
        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
        q_loc: NestedKey = "q_loc"
        q_scale: NestedKey = "q_scale"
        q_embedding: NestedKey = "q_embedding"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_likelihood",
        "loss_kl",
        "log_likelihood",
        "expert_accuracy",
        "q_scale_mean",
        "reward_loc_mean",
        "reward_scale_mean",
    ]

    encoder_network: TensorDictModule
    encoder_network_params: TensorDictParams
    target_encoder_network_params: TensorDictParams  # TorchRL's detached view (no target network is trained)

    def __init__(
        self,
        encoder: TensorDictModule,
        *,
        kernel: nn.Module | None = None,
        alpha: float | Literal["learn"] = 1.0,
        alpha_prior_loc: float | None = None,
        alpha_prior_scale: float | None = None,
        alpha_init: float | None = None,
        gamma: float = 0.99,
        prior_loc: PriorValue = 0.0,
        prior_scale: PriorValue = 1.0,
        prior_covariance: Callable[[TensorDictBase], torch.Tensor] | None = None,
        kl: Literal["meanfield", "full"] = "meanfield",
        num_expert: int | None = None,
        num_kl: int | None = None,
        action_space: Literal["categorical", "one_hot"] | None = None,
        transition: torch.Tensor | None = None,
        terminal: torch.Tensor | None = None,
        state_observations: torch.Tensor | None = None,
        contrast: ContrastActions | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ):
        # the constructor's arguments, for save_model / load_model (torchrl_qvirl.serialization)
        init_args = {k: v for k, v in locals().items() if k not in ("self", "encoder", "kernel", "__class__")}
        super().__init__()
        self._init_args = init_args
        self.continuous = scores_state_action_pairs(encoder, self.tensor_keys.action)
        if self.continuous:
            if contrast is None:
                raise ValueError(
                    "a continuous-action encoder (scoring (s, a) pairs) needs action_spec=Bounded(...) "
                    "to draw the contrast actions of App. B.3: pass contrast=ContrastActions(action_spec=...)"
                )
            if not isinstance(contrast, ContrastActions):
                raise TypeError(f"contrast must be a ContrastActions, got {type(contrast).__name__}")
            if transition is not None:
                raise ValueError("known tabular dynamics need a discrete-action encoder")
            if contrast.kl_contrast_actions and (callable(prior_loc) or callable(prior_scale)):
                raise ValueError("kl_contrast_actions needs a constant reward prior (a callable prior sees only recorded actions)")
        elif contrast is not None:
            raise ValueError("contrast=ContrastActions(...) needs a continuous-action encoder (scoring (s, a) pairs); "
                             "with discrete actions Eq. 9 runs over all of them (for the KL at every action: use known dynamics)")
        alpha_kwargs = {"alpha_prior_loc": alpha_prior_loc, "alpha_prior_scale": alpha_prior_scale, "alpha_init": alpha_init}
        learn_alpha = _check_alpha(alpha, **alpha_kwargs)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if kl not in ("meanfield", "full"):
            raise ValueError(f"kl must be 'meanfield' or 'full', got {kl!r}")
        action_space = canonical_action_space(action_space)
        if prior_covariance is not None and kl != "full":
            raise ValueError("prior_covariance needs kl='full' (a mean-field KL has no covariance)")
        for name, value in (("num_expert", num_expert), ("num_kl", num_kl)):
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be a positive dataset size, got {value}")
        if not callable(prior_scale) and bool((torch.as_tensor(prior_scale) <= 0).any()):
            raise ValueError("prior_scale must be positive")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if reduction == "none" and kl == "full":
            raise ValueError("reduction='none' needs per-point KL terms: kl='meanfield' (the full KL is one joint term)")
        self.reduction = reduction
        self.convert_to_functional(encoder, "encoder_network")
        c = contrast if contrast is not None else _DISCRETE
        self.num_contrast_actions = int(c.num_contrast_actions)
        self.kl_contrast_actions = int(c.kl_contrast_actions)
        self.kl_contrast_weight = float(c.kl_contrast_weight)
        self.kl_contrast_next = c.kl_contrast_next
        self._proposal = [c.proposal]  # a reference, not a submodule: the policy is trained by its own loss
        self.num_proposed_contrast = int(c.num_proposed_contrast)
        self.num_next_candidates = int(c.num_next_candidates) if c.num_next_candidates is not None else self.num_contrast_actions
        if self.continuous:
            low, high = action_box(c.action_spec)  # one action's box (batched-env specs are [*B, act])
            self.register_buffer("action_low", low)
            self.register_buffer("action_high", high)
            set_boundary_prob(self, "contrast_boundary_prob", c.contrast_boundary_prob, low)
        else:
            self.contrast_boundary_prob = 0.0
        self.kernel = kernel if kernel is not None else RBFKernel()
        self.learn_alpha = learn_alpha
        if learn_alpha:  # q(α) = LogNormal(m, s²), trained with the Q posterior; prior LogNormal(m_0, s_0²)
            self.alpha = "learn"
            init = ALPHA_DEFAULTS["alpha_init"] if alpha_init is None else float(alpha_init)
            self.log_alpha_loc = nn.Parameter(torch.tensor(math.log(init)))
            self.log_alpha_log_scale = nn.Parameter(torch.tensor(math.log(ALPHA_INIT_SCALE)))
            for name, value in (("alpha_prior_loc", alpha_prior_loc), ("alpha_prior_scale", alpha_prior_scale)):
                self.register_buffer(name, torch.tensor(ALPHA_DEFAULTS[name] if value is None else float(value)))
            self.out_keys = [*self.out_keys, "loss_alpha_kl", "alpha_mean", "alpha_log_scale"]  # this instance only
        else:
            self.alpha = float(alpha)
        self.gamma = float(gamma)
        # tensor priors are buffers, so .to(device) moves them (callables and numbers stay as given)
        for name, value in (("prior_loc", prior_loc), ("prior_scale", prior_scale)):
            if isinstance(value, torch.Tensor):
                self.register_buffer(name, value.detach().clone())
            else:
                setattr(self, name, value)
        self.prior_covariance = prior_covariance
        self.kl = kl
        # Dataset sizes live in a buffer (not Python numbers) so that stacked copies of the loss
        # with different datasets (e.g. seeds under torch.vmap) each use their own.
        self._has_num_expert = num_expert is not None
        self._has_num_kl = num_kl is not None
        self.register_buffer(
            "dataset_sizes", torch.tensor([float(num_expert or 0), float(num_kl or 0)]), persistent=True
        )
        self.action_space = action_space
        dyn = (transition, terminal, state_observations)
        if any(x is not None for x in dyn) and not all(x is not None for x in dyn):
            raise ValueError("known dynamics need all of transition, terminal and state_observations")
        self.known_dynamics = transition is not None
        if self.known_dynamics:
            if transition.ndim != 3 or transition.shape[0] != transition.shape[2]:
                raise ValueError(f"transition must be [S, A, S], got {tuple(transition.shape)}")
            if terminal.shape != transition.shape[:1]:
                raise ValueError(f"terminal must be [S]={tuple(transition.shape[:1])}, got {tuple(terminal.shape)}")
            if state_observations.shape[0] != transition.shape[0]:
                raise ValueError(
                    f"state_observations must have S={transition.shape[0]} rows, got {state_observations.shape[0]}"
                )
            self.register_buffer("transition", transition.float())
            self.register_buffer("terminal", terminal.bool())
            self.register_buffer("state_observations", state_observations)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def num_expert(self) -> int | None:
        """N_E, or ``None`` when the expert batch is taken as the whole set."""
        return int(self.dataset_sizes[0]) if self._has_num_expert else None

    @property
    def num_kl(self) -> int | None:
        """N_KL, or ``None`` when the KL batch is taken as the whole set."""
        return int(self.dataset_sizes[1]) if self._has_num_kl else None

    def set_dataset_sizes(self, num_expert: int | None = None, num_kl: int | None = None) -> None:
        """Update N_E / N_KL (e.g. as the online storage grows). The sizes live in the ``dataset_sizes``
        buffer, so ``state_dict`` / ``load_state_dict`` carry them (0 there stands for ``None``: the batch
        is the whole set)."""
        for name, value in (("num_expert", num_expert), ("num_kl", num_kl)):
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be a positive dataset size, got {value}")
        if num_expert is not None:
            self._has_num_expert = True
            self.dataset_sizes[0] = float(num_expert)
        if num_kl is not None:
            self._has_num_kl = True
            self.dataset_sizes[1] = float(num_kl)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        key = prefix + "dataset_sizes"
        if key not in state_dict:  # a state dict from before the sizes were saved: keep the constructor's
            if key in missing_keys:
                missing_keys.remove(key)
            return
        sizes = state_dict[key]
        if isinstance(sizes, torch.Tensor) and sizes.shape == (2,) and not sizes.is_meta:
            # sizes are positive when given (checked above and in __init__), 0 when not
            self._has_num_expert, self._has_num_kl = bool(sizes[0] > 0), bool(sizes[1] > 0)

    def _draws_random_numbers(self) -> bool:
        """Continuous actions draw contrast actions and next-state candidates; ``alpha="learn"`` draws α."""
        return self.continuous or self.learn_alpha

    @property
    def in_keys(self):
        """The entries :meth:`forward` reads from a strictly-batch input (the expert batch under ``"expert"``;
        a ``"kl"`` batch and ``"kl_weight"`` are optional): the encoder's observation entries, the action, and,
        without known dynamics, the next observation entries and ``("next", terminated)``."""
        keys = self.tensor_keys
        expert = keys.expert
        obs_keys = [k for k in self.encoder_network.in_keys if not (self.continuous and unravel_key(k) == unravel_key(keys.action))]
        out = [(expert, k) for k in obs_keys] + [(expert, keys.action)]
        proposal = self._proposal[0]
        if proposal is not None and self.num_proposed_contrast:  # the proposal samples contrasts at s
            out += [(expert, k) for k in proposal.in_keys]
        if not self.known_dynamics:  # the KL over the expert batch reads its next states (Eq. 15)
            out += [(expert, "next", k) for k in obs_keys] + [(expert, "next", keys.terminated)]
            if proposal is not None:  # the proposal's deterministic action at s' is an Eq. 6 candidate
                out += [(expert, "next", k) for k in proposal.in_keys]
            if self.kl_contrast_next == "simulated":  # the branches recorded with the (expert-as-KL) rows
                from torchrl_qvirl.envs.simulated_contrasts import CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY

                out += [(expert, CONTRAST_ACTION_KEY), (expert, CONTRAST_NEXT_OBSERVATION_KEY)]
        return unique_keys(out)

    # ------------------------------------------------------------------ encoder calls
    def _posterior(self, td: TensorDictBase):
        """(μ_Q, σ_Q, e) of the encoder at ``td``'s observation: ``[*B, A]``, ``[*B, A]``, ``[*B, A, E]``."""
        td = td.select(*self.encoder_network.in_keys, strict=False).copy()
        missing = [k for k in self.encoder_network.in_keys if k not in td.keys(True)]
        if missing:
            raise KeyError(f"QVIRLLoss: input is missing the encoder's in_keys {missing}")
        with self.encoder_network_params.to_module(self.encoder_network):
            td = self.encoder_network(td)
        keys = self.tensor_keys
        return tuple(_get(td, k, "encoder output") for k in (keys.q_loc, keys.q_scale, keys.q_embedding))

    def _posterior_groups(self, tds: list[TensorDictBase]) -> list[tuple]:
        """:meth:`_posterior` of several ``[B_i]`` TensorDicts in one encoder call (their rows
        concatenated, then split): one pass through the network per step instead of one per group;
        the same values, since the encoder maps each row on its own."""
        keys = self.encoder_network.in_keys
        sizes = [td.batch_size[0] for td in tds]
        parts = []
        for td in tds:
            missing = [k for k in keys if k not in td.keys(True)]
            if missing:
                raise KeyError(f"QVIRLLoss: input is missing the encoder's in_keys {missing}")
            parts.append(td.select(*keys))
        outs = self._posterior(torch.cat(parts, 0))
        return list(zip(*(o.split(sizes, 0) for o in outs)))

    def standalone_encoder(self) -> TensorDictModule:
        """A copy of the encoder holding the trained parameters (e.g. for an apprentice or an ensemble)."""
        network = copy.deepcopy(self.encoder_network)
        self.encoder_network_params.detach().clone().to_module(network)
        return network

    @under_sampling_mode
    def reward_posterior(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior moments of the reward of each transition (Lemma 1, Eq. 15): ``(μ_R, σ_R)``, each ``[*B]``.

        ``td [*B]`` holds the state, the action, ``("next", <observation>)`` and ``("next", "terminated")``
        (keys as set by :meth:`set_keys`). R(s, a) ≈ Q(s, a) − γ(1 − terminated) Q(s', â') with
        â' = argmax μ_Q(s', ·) (Eq. 6): over all actions when they are discrete; for continuous actions
        over ``num_next_candidates`` draws from the box (with ``contrast_boundary_prob``, the proposal's
        deterministic action among them when a proposal is set), so two calls can differ where μ_Q(s', ·)
        is flat. Differentiable; call it under ``torch.no_grad()`` to score data.
        """
        batch = td.batch_size
        if batch.numel() == 0:
            raise ValueError("reward_posterior: the transitions are empty")
        flat = td.reshape(-1)
        moments = None
        if self.continuous:
            next_td = _get(flat, "next", "transitions")
            next_action = self._greedy_next_action(next_td)
            action = _get(flat, self.tensor_keys.action, "transitions").unsqueeze(-2).to(self.action_low.dtype)
            (t_loc, t_scale, t_e), (n_loc, n_scale, n_e) = self._score_groups([(flat, action), (next_td, next_action)])
            moments = ((t_loc[..., 0], t_scale[..., 0], t_e[..., 0, :]), (n_loc[..., 0], n_scale[..., 0], n_e[..., 0, :]), None)
        _, r_loc, r_scale, _, _ = self._transition_rewards(flat, moments, covariance=False)
        return r_loc.reshape(batch), r_scale.reshape(batch)

    def _action_index(self, action: torch.Tensor, num_actions: int, batch_shape) -> torch.Tensor:
        space = self.action_space
        if space is None:
            space = "one_hot" if action.shape == (*batch_shape, num_actions) and num_actions > 1 else "categorical"
        if space == "one_hot":
            if action.shape != (*batch_shape, num_actions):
                raise ValueError(f"one-hot action must be {(*batch_shape, num_actions)}, got {tuple(action.shape)}")
            return (action.to(torch.uint8) if action.dtype == torch.bool else action).argmax(-1)
        if action.shape == (*batch_shape, 1):
            action = action.squeeze(-1)
        if action.shape != tuple(batch_shape):
            raise ValueError(f"categorical action must be {tuple(batch_shape)} or [..., 1], got {tuple(action.shape)}")
        if action.is_floating_point():
            raise ValueError(f"categorical action must be an integer tensor, got {action.dtype}")
        return action.long()

    # ------------------------------------------------------------------ forward
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        expert = tensordict.get(keys.expert, default=None)
        if expert is None:
            expert = tensordict
        if expert.batch_dims != 1:
            raise ValueError(
                f"expert batch must have one batch dim, got batch_size={tuple(expert.batch_size)} "
                f"(no {keys.expert!r} entry was found, so the input itself was taken as the expert batch)"
                if expert is tensordict
                else f"expert batch must have one batch dim, got batch_size={tuple(expert.batch_size)}"
            )
        batch_e = expert.batch_size[0]
        if batch_e == 0:
            raise ValueError("the expert batch is empty: the likelihood needs at least one demonstration")
        n_expert = self.dataset_sizes[0] if self._has_num_expert else batch_e

        kl_td, n_kl, continuous_kl, discrete_kl = None, None, None, None
        if not self.known_dynamics:
            kl_td = tensordict.get(keys.kl, default=None) if expert is not tensordict else None
            if kl_td is None or kl_td.batch_size.numel() == 0:
                kl_td, n_kl = expert, n_expert
            else:
                n_kl = self.dataset_sizes[1] if self._has_num_kl else kl_td.batch_size[0]

        # Likelihood (Eq. 9) at the expert actions.
        if self.continuous:  # Eq. 9 over the expert action and uniform contrast actions (App. B.3)
            (loc, scale, emb), continuous_kl = self._continuous_moments(expert, kl_td)
            idx = torch.zeros(expert.batch_size, dtype=torch.long, device=loc.device)
        elif self.known_dynamics:
            loc, scale, emb = self._posterior(expert)
        else:  # one encoder call for the expert rows, the KL rows and their next states
            groups = [expert] if kl_td is expert else [expert, kl_td]
            posteriors = self._posterior_groups(groups + [_get(kl_td, "next", "KL")])
            (loc, scale, emb), discrete_kl = posteriors[0], (posteriors[-2], posteriors[-1])
        if not self.continuous:
            idx = self._action_index(_get(expert, keys.action, "expert"), loc.shape[-1], expert.batch_size)
        # Only the demonstrated action's row of Eq. 9 is needed: O(A) pairs, not O(A²).
        chosen_emb = emb.gather(-2, idx[..., None, None].expand(*idx.shape, 1, emb.shape[-1]))
        corr_row = self.kernel(chosen_emb, emb).squeeze(-2)
        alpha = self._draw_alpha(loc) if self.learn_alpha else self.alpha
        log_lik = meanfield_log_prob_at(loc, scale, corr_row, idx, alpha)

        # KL to the reward prior (Eq. 10): per KL point (mean-field) or one joint term (full).
        if self.known_dynamics:
            points, r_loc, r_scale, r_cov = self.tabular_rewards()
            r_loc, r_scale = r_loc.reshape(-1), r_scale.reshape(-1)
            kl_rows = self._kl_terms(points, r_loc, r_scale, r_cov)
            kl_total = kl_rows.sum()
        else:
            weight = kl_td.get(keys.kl_weight, default=None)
            points, r_loc, r_scale, r_cov, contrast = self._transition_rewards(
                kl_td, continuous_kl, discrete_moments=discrete_kl)
            if weight is not None:
                weight = weight.reshape(r_loc.shape).to(r_loc.dtype)
                kl_rows = self._kl_terms(points, r_loc, r_scale, r_cov, weight)
                kl_total = kl_rows.sum()
            else:
                kl_rows = self._kl_terms(points, r_loc, r_scale, r_cov)
                kl_total = kl_rows.sum() * (n_kl / r_loc.shape[0])
                if self.reduction == "none":
                    kl_rows = kl_rows * (n_kl / r_loc.shape[0])
            if contrast is not None:  # Eq. 10 over sampled actions too (App. B.3)
                c_loc, c_scale, rows = contrast
                prior_loc, prior_scale = self._prior_moments(points, r_loc)
                if rows is not None:  # simulated branches at these rows only
                    prior_loc, prior_scale = prior_loc[rows], prior_scale[rows]
                c_kl = gaussian_kl(c_loc, c_scale, prior_loc.unsqueeze(-1), prior_scale.unsqueeze(-1)).mean(-1)
                row_weight = weight if weight is not None else torch.full_like(r_loc, n_kl / r_loc.shape[0])
                c_rows = c_kl * (row_weight if rows is None else row_weight[rows])
                kl_total = kl_total + self.kl_contrast_weight * c_rows.sum()
                if self.reduction == "none":
                    kl_rows = (kl_rows + self.kl_contrast_weight * c_rows if rows is None
                               else kl_rows.index_add(0, rows, self.kl_contrast_weight * c_rows))
        # reduction (as TorchRL's BCLoss): "mean" = -ELBO / N_E; "sum" = B_E times it (the minibatch
        # estimate of -ELBO over B_E rows); "none" = the per-row terms of "sum"
        if self.reduction == "mean":
            loss_likelihood, loss_kl = -log_lik.mean(), kl_total / n_expert
        elif self.reduction == "sum":
            loss_likelihood, loss_kl = -log_lik.sum(), kl_total * (batch_e / n_expert)
        else:
            loss_likelihood, loss_kl = -log_lik, kl_rows * (batch_e / n_expert)

        with torch.no_grad():
            accuracy = (loc.argmax(-1) == idx).float().mean()
        out = {
            "loss_likelihood": loss_likelihood,
            "loss_kl": loss_kl,
            "log_likelihood": log_lik.detach().mean(),
            "expert_accuracy": accuracy,
            "q_scale_mean": scale.detach().mean(),
            "reward_loc_mean": r_loc.detach().mean(),
            "reward_scale_mean": r_scale.detach().mean(),
        }
        if self.learn_alpha:  # KL(q(α) || p(α)), once for the whole set: divided by N_E like loss_kl
            out["loss_alpha_kl"] = self._alpha_kl() / n_expert * (1.0 if self.reduction == "mean" else batch_e)
            with torch.no_grad():
                out["alpha_mean"] = (self.log_alpha_loc + 0.5 * self.log_alpha_log_scale.exp().pow(2)).exp()
                out["alpha_log_scale"] = self.log_alpha_log_scale.detach().clone()
        return TensorDict(out, batch_size=[])
