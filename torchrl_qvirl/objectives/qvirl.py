"""QVIRL loss: the negative ELBO of Eq. 4/10 over TensorDicts."""
from __future__ import annotations

import copy

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import Bounded
from torchrl.objectives.common import LossModule

from torchrl_qvirl.functional import (
    gaussian_kl,
    gaussian_kl_full,
    meanfield_log_prob_at,
    reward_moments,
    tabular_reward_moments,
    transition_reward_covariance,
)
from torchrl_qvirl.modules.action_box import (action_box, canonical_action_space, check_boundary_prob,
                                              scores_state_action_pairs, set_boundary_prob, uniform_box_actions)
from torchrl_qvirl.modules.kernels import RBFKernel

__all__ = ["QVIRLLoss", "PriorValue"]

#: A prior moment: a number, a tensor broadcastable to the KL points, or a callable mapping the
#: KL-point TensorDict (with observation and action entries) to a ``[*B]`` tensor.
PriorValue = float | torch.Tensor | Callable[[TensorDictBase], torch.Tensor]

def _get(td: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
    """``td[key]``, or a KeyError that names the missing key (tensordict returns None)."""
    value = td.get(key, default=None)
    if value is None:
        raise KeyError(f"QVIRLLoss: the {what} batch has no entry {key!r} (keys: {list(td.keys(True, True))})")
    return value


#: Defaults of the ``alpha="learn"`` keyword arguments: prior LogNormal(0, 1²) (median α = 1, 90 %
#: of its mass in [0.19, 5.2]) and q(α) initialised at median 1.
ALPHA_DEFAULTS = {"alpha_prior_loc": 0.0, "alpha_prior_scale": 1.0, "alpha_init": 1.0}
#: Initial std s of log α under q(α) (``log_alpha_log_scale = log ALPHA_INIT_SCALE``).
ALPHA_INIT_SCALE = 0.1


def _check_alpha(alpha, **alpha_kwargs) -> bool:
    """Validate ``alpha`` (a positive number or ``"learn"``) and the ``alpha="learn"`` keyword arguments
    (``alpha_prior_loc``, ``alpha_prior_scale``, ``alpha_init``; ``None`` = not given); True when α is learnt."""
    given = {name: value for name, value in alpha_kwargs.items() if value is not None}
    if not isinstance(alpha, str):
        if given:
            raise ValueError(f"{', '.join(given)} only apply with alpha='learn' (got alpha={alpha!r})")
        try:
            value = float(alpha)
        except (TypeError, ValueError):
            raise ValueError(f"alpha must be a positive number or 'learn', got {alpha!r}") from None
        if isinstance(alpha, bool) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"alpha must be positive, got {alpha!r}")
        return False
    if alpha != "learn":
        raise ValueError(f"alpha must be a positive number or 'learn', got {alpha!r}")
    for name, value in given.items():
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        if name != "alpha_prior_loc" and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    return True


#: Weight of the identity mixed into kernel matrices used as full covariances: keeps Σ_Q
#: positive definite when embeddings coincide, while keeping a unit diagonal.
KERNEL_NUGGET = 1e-4


class QVIRLLoss(LossModule):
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
    [S, *obs]), the KL runs exactly over every (s, a) of the finite MDP (Eq. 10) and the ``"kl"``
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
        action_spec, num_contrast_actions: continuous actions (App. B.3), for an encoder over
            (s, a) pairs: Eq. 9 runs over the expert action plus ``num_contrast_actions`` actions
            drawn uniformly from the ``Bounded`` spec, and the next-state argmax of Eq. 6 over as
            many uniform candidates (the paper uses 100).
        kl_contrast_actions, kl_contrast_weight: continuous actions only. App. B.3 replaces the
            action space by the sampled actions "in all equations", Eq. 10's KL over S×A included.
            With ``kl_contrast_actions = M > 0`` each KL row (s, a, s') adds the mean-field KL of
            R(s, a_m) ≈ Q(s, a_m) - γ Q(s', â') for M uniform actions a_m, the next state of the
            recorded transition standing in for that of a_m (one short control step apart), weighted
            ``kl_contrast_weight`` / M per row (so the M actions count as ``kl_contrast_weight``
            extra actions of the state). Default 0: the KL runs over recorded (s, a) only.
        kl_contrast_next: ``"recorded"`` (above: the row's next state stands in for each a_m's) or
            ``"simulated"`` (the Safety issue's H2): the M actions and the next state each reaches are
            read from the KL rows' ``"contrast_action"`` ``[B, M, act]`` and
            ``"contrast_next_observation"`` ``[B, M, obs]`` entries (recorded at collection time by
            :class:`~torchrl_qvirl.envs.SimulatedContrastActions`), so R(s, a_m) = Q(s, a_m) − γ Q(s'_m, â'_m)
            with â'_m the argmax of Eq. 6 at s'_m (branches are non-terminal). Rows without such entries
            (``"contrast_valid"`` False, as :class:`~torchrl_qvirl.data.QVIRLReplay` pads the
            demonstrations' rows; or a batch of expert rows only) add no contrast term.
        proposal, num_proposed_contrast, num_next_candidates: continuous actions only (App. B.3's
            suggested improvement). ``proposal``, a probabilistic actor (e.g. the mean apprentice of
            :func:`~torchrl_qvirl.modules.make_posterior_policy`, trained by
            :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss`), is called without autograd and
            not registered as a submodule: ``num_proposed_contrast`` of the C contrast actions of
            Eq. 9 are its samples at the expert state, and its deterministic action at s' is one of
            the ``num_next_candidates`` (default C) candidates of Eq. 6's argmax.
        contrast_boundary_prob: continuous actions only: each coordinate of every sampled action
            (Eq. 9's contrasts, Eq. 6's candidates, the KL contrasts) sits on its nearer face of the
            box with this probability (a number, or a tensor ``[act]``, e.g. the demonstrations'
            :func:`~torchrl_qvirl.modules.action_box.face_share`) (:func:`~torchrl_qvirl.modules.action_box.uniform_box_actions`);
            default 0, the paper's uniform draws. For envs that clip actions to the box, whose
            experts saturate.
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
        action_spec: Bounded | None = None,
        num_contrast_actions: int = 100,
        kl_contrast_actions: int = 0,
        kl_contrast_weight: float = 1.0,
        kl_contrast_next: Literal["recorded", "simulated"] = "recorded",
        proposal: TensorDictModule | None = None,
        num_proposed_contrast: int = 0,
        num_next_candidates: int | None = None,
        contrast_boundary_prob: float | torch.Tensor = 0.0,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ):
        # the constructor's arguments, for save_model / load_model (torchrl_qvirl.serialization)
        init_args = {k: v for k, v in locals().items() if k not in ("self", "encoder", "kernel", "__class__")}
        super().__init__()
        self._init_args = init_args
        self.continuous = scores_state_action_pairs(encoder, self.tensor_keys.action)
        if self.continuous:
            if not isinstance(action_spec, Bounded):
                raise ValueError(
                    "a continuous-action encoder (scoring (s, a) pairs) needs action_spec=Bounded(...) "
                    "to draw the contrast actions of App. B.3"
                )
            if num_contrast_actions < 1:
                raise ValueError(f"num_contrast_actions must be >= 1, got {num_contrast_actions}")
            if transition is not None:
                raise ValueError("known tabular dynamics need a discrete-action encoder")
        if kl_contrast_actions < 0:
            raise ValueError(f"kl_contrast_actions must be >= 0, got {kl_contrast_actions}")
        if kl_contrast_actions and not self.continuous:
            raise ValueError("kl_contrast_actions needs a continuous-action encoder (discrete actions: use known dynamics)")
        if proposal is not None or num_proposed_contrast or num_next_candidates is not None:
            if not self.continuous:
                raise ValueError("proposal / num_proposed_contrast / num_next_candidates need a continuous-action encoder")
        if proposal is not None and not hasattr(proposal, "get_dist"):
            raise TypeError(f"proposal must be a probabilistic actor with get_dist, got {type(proposal).__name__}")
        if num_proposed_contrast and proposal is None:
            raise ValueError("num_proposed_contrast > 0 needs a proposal policy")
        if not 0 <= num_proposed_contrast <= num_contrast_actions:
            raise ValueError(f"num_proposed_contrast must be in [0, num_contrast_actions={num_contrast_actions}], got {num_proposed_contrast}")
        if num_next_candidates is not None and num_next_candidates < 1:
            raise ValueError(f"num_next_candidates must be >= 1, got {num_next_candidates}")
        contrast_boundary_prob = check_boundary_prob(contrast_boundary_prob, "contrast_boundary_prob")
        if (isinstance(contrast_boundary_prob, torch.Tensor) or contrast_boundary_prob) and not self.continuous:
            raise ValueError("contrast_boundary_prob needs a continuous-action encoder")
        if kl_contrast_next not in ("recorded", "simulated"):
            raise ValueError(f"kl_contrast_next must be 'recorded' or 'simulated', got {kl_contrast_next!r}")
        if kl_contrast_next == "simulated" and not kl_contrast_actions:
            raise ValueError("kl_contrast_next='simulated' needs kl_contrast_actions = M > 0 (the branches per state)")
        if kl_contrast_weight < 0:
            raise ValueError(f"kl_contrast_weight must be >= 0, got {kl_contrast_weight}")
        if kl_contrast_actions and (callable(prior_loc) or callable(prior_scale)):
            raise ValueError("kl_contrast_actions needs a constant reward prior (a callable prior sees only recorded actions)")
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
        self.num_contrast_actions = int(num_contrast_actions)
        self.kl_contrast_actions = int(kl_contrast_actions)
        self.kl_contrast_weight = float(kl_contrast_weight)
        self.kl_contrast_next = kl_contrast_next
        self._proposal = [proposal]  # a reference, not a submodule: the policy is trained by its own loss
        self.num_proposed_contrast = int(num_proposed_contrast)
        self.num_next_candidates = int(num_next_candidates) if num_next_candidates is not None else self.num_contrast_actions
        if self.continuous:
            low, high = action_box(action_spec)  # one action's box (batched-env specs are [*B, act])
            self.register_buffer("action_low", low)
            self.register_buffer("action_high", high)
            set_boundary_prob(self, "contrast_boundary_prob", contrast_boundary_prob, low)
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
        """Update N_E / N_KL (e.g. as the online storage grows)."""
        if num_expert is not None:
            self._has_num_expert = True
            self.dataset_sizes[0] = float(num_expert)
        if num_kl is not None:
            self._has_num_kl = True
            self.dataset_sizes[1] = float(num_kl)

    @property
    def in_keys(self):
        obs_keys = list(self.encoder_network.in_keys)
        keys = [(self.tensor_keys.expert, k) for k in obs_keys]
        keys.append((self.tensor_keys.expert, self.tensor_keys.action))
        keys += [(self.tensor_keys.expert, "next", k) for k in obs_keys]
        keys.append((self.tensor_keys.expert, "next", self.tensor_keys.terminated))
        return keys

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

    def _uniform_actions(self, batch_shape, num: int | None = None) -> torch.Tensor:
        """``num`` (default ``num_contrast_actions``) actions per row from the box, uniform with
        ``contrast_boundary_prob`` atoms on its faces: ``[*batch_shape, num, act]``."""
        num = self.num_contrast_actions if num is None else num
        return uniform_box_actions(self.action_low, self.action_high, batch_shape, num,
                                   boundary_prob=self.contrast_boundary_prob)

    def _candidate_posterior(self, td: TensorDictBase, actions: torch.Tensor):
        """Continuous actions: (μ_Q, σ_Q, e) at (s, a_n) for candidates ``actions [*B, N, act]``:
        ``[*B, N]``, ``[*B, N]``, ``[*B, N, E]``."""
        action_key = self.tensor_keys.action
        obs_keys = [k for k in self.encoder_network.in_keys if k != action_key]
        n = actions.shape[-2]
        cand = td.select(*obs_keys).unsqueeze(-1).expand(*td.batch_size, n).clone(False)
        cand.set(action_key, actions)
        return self._posterior(cand)

    def _score_groups(self, groups):
        """Continuous actions: (μ_Q, σ_Q, e) ``[n, N]``, ``[n, N]``, ``[n, N, E]`` for each group
        ``(td [n], actions [n, N, act])``. A :meth:`QVIRLEncoder.mlp` encoder scores all groups in
        one pass with its first layer factorised (``score_candidate_groups``); any other encoder
        is called once per group on an expanded TensorDict."""
        module = self.encoder_network.module
        action_key = self.tensor_keys.action
        obs_keys = [k for k in self.encoder_network.in_keys if k != action_key]
        if getattr(module, "scores_candidate_groups", False) and len(obs_keys) == 1:
            inputs = [(_get(td, obs_keys[0], "encoder input"), actions) for td, actions in groups]
            with self.encoder_network_params.to_module(self.encoder_network):
                return module.score_candidate_groups(inputs)
        return [self._candidate_posterior(td, actions) for td, actions in groups]

    def _continuous_moments(self, expert: TensorDictBase, kl_td: TensorDictBase):
        """All encoder outputs of one continuous-action step (App. B.3).

        Returns ``(expert [B_E, 1+C], (kl_taken [B_KL], kl_next [B_KL], kl_contrast [B_KL, M] or None))``,
        each a (μ_Q, σ_Q, e) triple: Eq. 9 over the expert action and C contrast actions (uniform, the
        first ``num_proposed_contrast`` of them drawn from the ``proposal`` policy at s); Eq. 15 at the
        recorded (s, a) and at â' = argmax of μ_Q(s', ·) over ``num_next_candidates`` candidates
        (Eq. 6; uniform, the first replaced by the proposal's deterministic action at s'), plus the
        ``kl_contrast_actions``. The argmax is scored without autograd and only
        â' is re-scored with it: the same values and gradients as scoring all C with autograd
        (the gather passes gradient to â' alone), without C backward rows per transition.
        """
        keys = self.tensor_keys
        action = _get(expert, keys.action, "expert")
        contrast = self._uniform_actions(expert.batch_size)
        next_td = _get(kl_td, "next", "KL")
        next_action = self._greedy_next_action(next_td)
        proposal = self._proposal[0]
        if proposal is not None and self.num_proposed_contrast:  # App. B.3: the apprentice proposes contrasts
            with torch.no_grad():
                drawn = proposal.get_dist(expert.select(*proposal.in_keys).copy()).sample((self.num_proposed_contrast,))
            contrast = torch.cat([drawn.movedim(0, -2), contrast[..., self.num_proposed_contrast:, :]], -2)
        expert_actions = torch.cat([action.unsqueeze(-2).to(self.action_low.dtype), contrast.to(self.action_low.dtype)], -2)
        kl_actions = _get(kl_td, keys.action, "KL").unsqueeze(-2).to(self.action_low.dtype)
        if self.kl_contrast_actions and self.kl_contrast_next == "recorded":
            kl_actions = torch.cat([kl_actions, self._uniform_actions(kl_td.batch_size, self.kl_contrast_actions)], -2)
        groups = [(expert, expert_actions), (kl_td, kl_actions), (next_td, next_action)]
        simulated = self._simulated_contrast_groups(kl_td) if self.kl_contrast_next == "simulated" else None
        if simulated is not None:
            groups += simulated[1:]
        scored = self._score_groups(groups)
        expert_q, (k_loc, k_scale, k_e), (n_loc, n_scale, n_e) = scored[:3]
        taken = (k_loc[..., 0], k_scale[..., 0], k_e[..., 0, :])
        greedy_next = (n_loc[..., 0], n_scale[..., 0], n_e[..., 0, :])
        contrast = None
        if simulated is not None:
            rows, (c_loc, c_scale, c_e), (s_loc, s_scale, s_e) = simulated[0], scored[3], scored[4]
            shape = c_loc.shape  # [V, M]
            contrast = ("simulated", rows, (c_loc, c_scale, c_e),
                        (s_loc.reshape(shape), s_scale.reshape(shape), s_e.reshape(*shape, -1)))
        elif self.kl_contrast_actions and self.kl_contrast_next == "recorded":
            contrast = (k_loc[..., 1:], k_scale[..., 1:], k_e[..., 1:, :])
        return expert_q, (taken, greedy_next, contrast)

    def _simulated_contrast_groups(self, kl_td: TensorDictBase):
        """``kl_contrast_next="simulated"``: ``(rows [V], (td [V], a_m [V, M, act]), (s'_m td [V·M], â'_m [V·M, 1, act]))``
        for the V rows that carry simulator branches, or None when none does."""
        from torchrl_qvirl.envs.simulated_contrasts import CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY

        actions = kl_td.get(CONTRAST_ACTION_KEY, default=None)
        if actions is None:
            source = kl_td.get("source", default=None)
            if source is not None and bool((source == 0).all()):  # demonstrations only: no simulator branches
                return None
            raise KeyError(f"kl_contrast_next='simulated' needs {CONTRAST_ACTION_KEY!r} and {CONTRAST_NEXT_OBSERVATION_KEY!r} "
                           "entries in the KL batch (collect with torchrl_qvirl.envs.SimulatedContrastActions)")
        valid = kl_td.get("contrast_valid", default=None)
        rows = (valid.reshape(-1).nonzero().squeeze(-1) if valid is not None
                else torch.arange(kl_td.batch_size[0], device=actions.device))
        if rows.numel() == 0:
            return None
        if actions.shape[-2] != self.kl_contrast_actions:
            raise ValueError(f"the KL rows carry {actions.shape[-2]} simulated contrast actions, the loss has "
                             f"kl_contrast_actions={self.kl_contrast_actions}")
        obs_keys = [k for k in self.encoder_network.in_keys if k != self.tensor_keys.action]
        if len(obs_keys) != 1:
            raise ValueError("kl_contrast_next='simulated' needs an encoder over one observation entry and the action")
        sub = kl_td[rows]
        next_obs = _get(sub, CONTRAST_NEXT_OBSERVATION_KEY, "KL")
        num_rows, num = next_obs.shape[:2]
        branch_td = TensorDict({obs_keys[0]: next_obs.reshape(num_rows * num, *next_obs.shape[2:])},
                               batch_size=[num_rows * num])
        return rows, (sub, actions[rows].to(self.action_low.dtype)), (branch_td, self._greedy_next_action(branch_td))

    def standalone_encoder(self) -> TensorDictModule:
        """A copy of the encoder holding the trained parameters (e.g. for an apprentice or an ensemble)."""
        network = copy.deepcopy(self.encoder_network)
        self.encoder_network_params.detach().clone().to_module(network)
        return network

    def _greedy_next_action(self, next_td: TensorDictBase) -> torch.Tensor:
        """Continuous actions: â' = argmax of μ_Q(s', ·) (Eq. 6) over ``num_next_candidates`` box draws, the
        first replaced by the ``proposal``'s deterministic action at s' when one is set (App. B.3), scored
        without autograd: ``[B, 1, act]``."""
        candidates = self._uniform_actions(next_td.batch_size, self.num_next_candidates)
        proposal = self._proposal[0]
        with torch.no_grad():
            if proposal is not None:
                greedy = proposal.get_dist(next_td.select(*proposal.in_keys).copy()).deterministic_sample
                candidates = torch.cat([greedy.unsqueeze(-2), candidates[..., 1:, :]], -2)
            next_loc = self._score_groups([(next_td, candidates)])[0][0]
        pick = next_loc.argmax(-1)[..., None, None].expand(*next_td.batch_size, 1, candidates.shape[-1])
        return candidates.gather(-2, pick)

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

    def _prior_moments(self, points: TensorDictBase, like: torch.Tensor):
        def resolve(value):
            if callable(value):
                out = value(points)
            else:
                out = torch.as_tensor(value, dtype=like.dtype, device=like.device)
            return out.to(like.dtype).expand_as(like)

        return resolve(self.prior_loc), resolve(self.prior_scale)

    # ------------------------------------------------------------------ KL terms
    def _transition_rewards(self, td: TensorDictBase, continuous_moments=None, covariance: bool = True):
        """Reward moments (Eq. 15) of the transitions in ``td`` ``[B]``: (points, μ_R, σ_R, cov_R or None,
        the ``kl_contrast_actions``' ``(μ_R, σ_R, rows)``: ``[B, M]`` each and None, or ``[V, M]`` for the
        rows ``[V]`` with simulator branches; or None). Continuous actions take the
        Q moments from :meth:`_continuous_moments` (``continuous_moments``)."""
        take = lambda x, i: x.gather(-1, i.unsqueeze(-1)).squeeze(-1)  # noqa: E731
        take_emb = lambda x, i: x.gather(-2, i[..., None, None].expand(*i.shape, 1, x.shape[-1])).squeeze(-2)  # noqa: E731
        next_td = _get(td, "next", "KL")
        contrast_q = None
        if self.continuous:
            (q_loc, q_scale, e), (n_loc, n_scale, n_e), contrast_q = continuous_moments
            idx = _get(td, self.tensor_keys.action, "KL")
        else:
            loc, scale, emb = self._posterior(td)
            idx = self._action_index(_get(td, self.tensor_keys.action, "KL"), loc.shape[-1], td.batch_size)
            q_loc, q_scale, e = take(loc, idx), take(scale, idx), take_emb(emb, idx)
            next_loc, next_scale, next_emb = self._posterior(next_td)
            next_idx = next_loc.detach().argmax(-1)  # â' = argmax μ_Q(s', ·) (Eq. 6)
            n_loc, n_scale, n_e = take(next_loc, next_idx), take(next_scale, next_idx), take_emb(next_emb, next_idx)
        terminated = _get(next_td, self.tensor_keys.terminated, "KL ('next')")
        if terminated.shape == (*td.batch_size, 1):
            terminated = terminated.squeeze(-1)
        cross = self.kernel(e.unsqueeze(-2), n_e.unsqueeze(-2)).squeeze(-1).squeeze(-1)
        r_loc, r_scale = reward_moments(q_loc, q_scale, n_loc, n_scale, cross, self.gamma, terminated)
        contrast = None
        if contrast_q is not None and contrast_q[0] == "simulated":
            _, rows, (c_loc, c_scale, c_e), (s_loc, s_scale, s_e) = contrast_q
            cross_m = self.kernel(c_e.unsqueeze(-2), s_e.unsqueeze(-2)).squeeze(-1).squeeze(-1)  # [V, M]
            contrast = (*reward_moments(c_loc, c_scale, s_loc, s_scale, cross_m, self.gamma,
                                        torch.zeros_like(c_loc, dtype=torch.bool)), rows)
        elif contrast_q is not None:
            contrast = (*self._contrast_rewards(contrast_q, n_loc, n_scale, n_e, terminated), None)
        r_cov = None
        if self.kl == "full" and covariance:
            joint = torch.cat([e, n_e], dim=-2)
            corr = self._nugget(self.kernel(joint, joint))
            r_cov = transition_reward_covariance(q_scale, n_scale, corr, self.gamma, terminated)
        points = TensorDict(
            {k: td.get(k) for k in self.encoder_network.in_keys} | {self.tensor_keys.action: idx},
            batch_size=td.batch_size,
        )
        return points, r_loc, r_scale, r_cov, contrast

    def _contrast_rewards(self, contrast_q, n_loc, n_scale, n_e, terminated):
        """Reward moments of M uniform actions at each KL row's state (their Q moments
        ``contrast_q`` ``[B, M]``), with the recorded next state's greedy (μ_Q, σ_Q, e) standing in
        for theirs: ``(r_loc, r_scale)``, each ``[B, M]``."""
        c_loc, c_scale, c_e = contrast_q
        cross = self.kernel(c_e, n_e.unsqueeze(-2)).squeeze(-1)  # [B, M]
        expand = lambda x: x.unsqueeze(-1).expand_as(c_loc)  # noqa: E731
        return reward_moments(c_loc, c_scale, expand(n_loc), expand(n_scale), cross, self.gamma, expand(terminated))

    @staticmethod
    def _nugget(corr: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(corr.shape[-1], dtype=corr.dtype, device=corr.device)
        return (1.0 - KERNEL_NUGGET) * corr + KERNEL_NUGGET * eye

    def tabular_rewards(self):
        """Reward posterior of every (s, a) under known dynamics (Lemma 1):
        ``(points [S·A], r_loc [S, A], r_scale [S, A], r_cov [S·A, S·A])``."""
        if not self.known_dynamics:
            raise RuntimeError("tabular_rewards needs known dynamics (transition=...)")
        obs = self.state_observations
        td = TensorDict({self.encoder_network.in_keys[0]: obs}, batch_size=obs.shape[:1])
        loc, scale, emb = self._posterior(td)
        num_states, num_actions = loc.shape
        flat_emb = emb.reshape(num_states * num_actions, -1)
        corr = self._nugget(self.kernel(flat_emb, flat_emb))
        r_loc, r_scale, r_cov = tabular_reward_moments(
            loc, scale, corr, self.transition, self.gamma, self.terminal, return_cov=True
        )
        points = TensorDict(
            {
                self.encoder_network.in_keys[0]: obs.repeat_interleave(num_actions, dim=0),
                self.tensor_keys.action: torch.arange(num_actions, device=obs.device).repeat(num_states),
            },
            batch_size=[num_states * num_actions],
        )
        return points, r_loc, r_scale, r_cov

    def _kl_terms(self, points, r_loc, r_scale, r_cov, weight=None):
        """Per-point KL_i (mean-field, ``[N]``; w_i KL_i with weights) or the joint KL (full, a scalar;
        times mean w)."""
        prior_loc, prior_scale = self._prior_moments(points, r_loc)
        if self.kl == "meanfield":
            kl = gaussian_kl(r_loc, r_scale, prior_loc, prior_scale)
            return kl * weight if weight is not None else kl
        if self.prior_covariance is not None:
            prior_cov = self.prior_covariance(points).to(r_cov.dtype)
        else:
            prior_cov = torch.diag_embed(prior_scale.pow(2))
        kl = gaussian_kl_full(r_loc, r_cov, prior_loc, prior_cov)
        if weight is not None:
            kl = kl * weight.mean()
        return kl

    # ------------------------------------------------------------------ inferred rationality
    def _check_learn_alpha(self, what: str) -> None:
        if not self.learn_alpha:
            raise RuntimeError(f"{what} needs alpha='learn' (this loss has the fixed alpha={self.alpha})")

    def _draw_alpha(self, like: torch.Tensor) -> torch.Tensor:
        """One reparameterised draw α = exp(m + s·ε), ε ~ N(0, 1), shared by the whole batch: ``[]``."""
        eps = torch.randn((), dtype=like.dtype, device=like.device)
        m, log_s = self.log_alpha_loc.to(like.dtype), self.log_alpha_log_scale.to(like.dtype)
        return torch.exp(m + log_s.exp() * eps)

    def _alpha_kl(self) -> torch.Tensor:
        """KL(q(α) || p(α)) between the two log-normals: the KL between the normals of log α (the
        KL is invariant under the bijection α = exp(log α)): ``[]``."""
        return gaussian_kl(self.log_alpha_loc, self.log_alpha_log_scale.exp(), self.alpha_prior_loc, self.alpha_prior_scale)

    def alpha_posterior(self) -> torch.distributions.LogNormal:
        """The variational posterior q(α) = LogNormal(m, s²) of ``alpha="learn"`` (detached)."""
        self._check_learn_alpha("alpha_posterior")
        return torch.distributions.LogNormal(self.log_alpha_loc.detach().clone(),
                                             self.log_alpha_log_scale.detach().exp())

    def alpha_interval(self, level: float = 0.9) -> tuple[float, float]:
        """Central ``level`` credible interval of q(α): ``(exp(m - z s), exp(m + z s))`` with z the
        ``(1 + level) / 2`` standard-normal quantile."""
        self._check_learn_alpha("alpha_interval")
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level}")
        z = torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor((1.0 + level) / 2.0, dtype=torch.float64))
        m = float(self.log_alpha_loc.detach())
        s = float(self.log_alpha_log_scale.detach().exp())
        return math.exp(m - float(z) * s), math.exp(m + float(z) * s)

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

        kl_td, n_kl, continuous_kl = None, None, None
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
        else:
            loc, scale, emb = self._posterior(expert)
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
            points, r_loc, r_scale, r_cov, contrast = self._transition_rewards(kl_td, continuous_kl)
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
