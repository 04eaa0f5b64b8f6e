"""Distributions over discrete actions built from the Gaussian Q posterior (Sec. 3.1 Eq. 3, Sec. 3.5 Eq. 11).

At one state the encoder gives, per action a, μ_Q(s, a), σ_Q(s, a) and an embedding e(s, a); a kernel
gives the correlations, so the posterior over the A Q-values of the state is (Eq. 3)::

    Q(s, ·) ~ N(μ, Σ),   Σ = σσᵀ ⊙ C,   C = (1 - ν) K + ν I,   K_ab = k(e_a, e_b)

(ν = :data:`THOMPSON_NUGGET`, the same weight as the loss's ``KERNEL_NUGGET``). The action
distributions here are what a TorchRL :class:`~torchrl.modules.ProbabilisticActor` samples from:

* deterministic value (``deterministic_sample``, ``mode``, ``mean``): the risk-adjusted greedy action
  argmax_a μ_a - κ σ_a (Eq. 11), used under ``ExplorationType.DETERMINISTIC``/``MODE``/``MEAN``;
* random value (``sample()``, ``ExplorationType.RANDOM``): a Thompson (posterior-sampling) draw, i.e.
  one joint draw Q ~ N(μ, Σ) with the kernel correlations, then argmax_a Q_a.

Thompson rather than Boltzmann exploration: the posterior already says how uncertain each Q-value is
and how the actions co-vary, so a posterior draw explores exactly where the model is unsure and
needs no temperature; a Boltzmann draw softmax(μ/τ) would ignore σ_Q and Σ and add a free
hyperparameter. κ only shapes the deterministic choice: a Thompson draw samples the posterior itself.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.distributions import Distribution, constraints

from torchrl_qvirl.modules.kernels import RBFKernel

__all__ = ["THOMPSON_NUGGET", "LOG_PROB_QMC_POINTS", "QPosteriorThompson", "OneHotQPosteriorThompson"]

#: Weight ν of the identity mixed into the kernel correlation C = (1 - ν) K + ν I before its
#: Cholesky factor is taken: C stays positive definite (eigenvalues ≥ ν) when embeddings
#: coincide, with a unit diagonal. Equal to ``torchrl_qvirl.objectives.qvirl.KERNEL_NUGGET``.
THOMPSON_NUGGET = 1e-4

#: Sobol points of the quasi-Monte Carlo integral behind :meth:`QPosteriorThompson.log_prob` for
#: A > 2 actions (absolute error of the probabilities ≈ 1e-3, measured in tests/test_actor.py).
LOG_PROB_QMC_POINTS = 2**14
#: Seed of the scrambled Sobol sequence: the integral is a deterministic function of (μ, σ, C).
LOG_PROB_QMC_SEED = 0


class QPosteriorThompson(Distribution):
    r"""Categorical action distribution of the QVIRL posterior: Thompson draws, risk-adjusted greedy mode.

    Over the A discrete actions of each state, with ``Q ~ N(μ, σσᵀ ⊙ C)`` (Eq. 3, C the
    kernel correlation of the embeddings with nugget :data:`THOMPSON_NUGGET`):

    * :meth:`sample` draws Q jointly (μ + σ ⊙ L z, L the Cholesky factor of C, z ~ N(0, I)) and
      returns argmax_a Q_a: Thompson sampling, ``ExplorationType.RANDOM``.
    * :attr:`deterministic_sample` (and :attr:`mode`, :attr:`mean`) is argmax_a μ_a - κ σ_a
      (Eq. 11); ``ExplorationType.DETERMINISTIC``, ``MODE`` and ``MEAN`` all give it, so a
      non-random interaction type never reads the RNG. (``mean`` is not the expectation of the
      action index, which has no use as an action; it is the greedy action, as for ``mode``.)
      Ties go to the first action, as :func:`torch.argmax`.
    * :meth:`log_prob` is the exact probability that an action wins a Thompson draw for
      A ≤ 2 (A = 2: P(a = 0) = Φ((μ_0 - μ_1) / sqrt(σ_0² + σ_1² - 2 C_01 σ_0 σ_1))). For A > 2
      it is a Gaussian orthant probability with no closed form, integrated by randomised
      quasi-Monte Carlo: :data:`LOG_PROB_QMC_POINTS` scrambled Sobol points (fixed seed, so
      deterministic and independent of the global RNG) mapped to joint draws of Q, P(a) = the
      fraction whose argmax is a (absolute error ≈ 1e-3; a probability below ~1/points reads 0,
      i.e. log_prob −inf). Not differentiable in (μ, σ).

    Samples are action indices ``[*S, *B]`` (``torch.long`` unless ``dtype`` says otherwise),
    as :class:`torch.distributions.Categorical` and TorchRL's ``MaskedCategorical``; see
    :class:`OneHotQPosteriorThompson` for one-hot actions. Not reparameterisable
    (``has_rsample = False``): the argmax has no gradient.

    Args:
        loc: μ_Q ``[*B, A]``.
        scale: σ_Q ``[*B, A]`` (≥ 0).
        embedding: e ``[*B, A, E]``.

    Keyword Args:
        kernel: correlation kernel ``kernel(x1 [..., N, E], x2 [..., M, E]) -> [..., N, M]``
            with a unit diagonal; default :class:`RBFKernel` ℓ = 1, the default of ``QVIRLLoss``.
            Pass the loss's kernel when it is not the default (e.g. learnable).
        kappa: κ of Eq. 11 (see :func:`~torchrl_qvirl.modules.actor.risk_coefficient`). Default 0.
        dtype: dtype of the returned actions (default ``torch.long``).
        validate_args: as for :class:`torch.distributions.Distribution`.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl import QPosteriorThompson
        >>> loc = torch.tensor([[1.0, 0.8, 0.0]])        # [B=1, A=3]
        >>> scale = torch.tensor([[2.0, 0.1, 0.1]])
        >>> emb = torch.zeros(1, 3, 4)                   # identical embeddings: fully correlated
        >>> dist = QPosteriorThompson(loc, scale, emb, kappa=1.0)
        >>> dist.deterministic_sample                    # argmax of μ - κσ = [-1.0, 0.7, -0.1]
        tensor([1])
        >>> dist.sample((1000,)).shape                   # Thompson draws
        torch.Size([1000, 1])
    """

    arg_constraints = {
        "loc": constraints.independent(constraints.real, 1),
        "scale": constraints.independent(constraints.nonnegative, 1),
        "embedding": constraints.independent(constraints.real, 2),
    }
    has_rsample = False

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        embedding: torch.Tensor,
        *,
        kernel: nn.Module | None = None,
        kappa: float = 0.0,
        dtype: torch.dtype | None = None,
        validate_args: bool | None = None,
    ):
        if loc.ndim < 1 or loc.shape != scale.shape:
            raise ValueError(f"loc and scale must both be [*B, A], got {tuple(loc.shape)} and {tuple(scale.shape)}")
        if embedding.ndim != loc.ndim + 1 or embedding.shape[:-1] != loc.shape:
            raise ValueError(f"embedding must be [*B, A, E] for loc {tuple(loc.shape)}, got {tuple(embedding.shape)}")
        self.loc, self.scale, self.embedding = loc, scale, embedding
        self.kernel = kernel if kernel is not None else RBFKernel()
        self.kappa = float(kappa)
        self.action_dtype = dtype if dtype is not None else torch.long
        self.num_actions = loc.shape[-1]
        self._chol = None
        super().__init__(batch_shape=loc.shape[:-1], event_shape=self._event_shape_for(loc),
                         validate_args=validate_args)

    @staticmethod
    def _event_shape_for(loc: torch.Tensor) -> torch.Size:
        return torch.Size()

    # ------------------------------------------------------------------ moments of the posterior
    @property
    def score(self) -> torch.Tensor:
        """μ - κσ ``[*B, A]``, the objective of the deterministic choice (Eq. 11)."""
        return self.loc - self.kappa * self.scale

    @property
    def correlation(self) -> torch.Tensor:
        """C = (1 - ν) k(e, e) + ν I ``[*B, A, A]``."""
        eye = torch.eye(self.num_actions, dtype=self.loc.dtype, device=self.loc.device)
        corr = self.kernel(self.embedding, self.embedding).to(self.loc.dtype)
        return (1.0 - THOMPSON_NUGGET) * corr + THOMPSON_NUGGET * eye

    @property
    def covariance_matrix(self) -> torch.Tensor:
        """Σ = σσᵀ ⊙ C ``[*B, A, A]`` (Eq. 3)."""
        return self.scale.unsqueeze(-1) * self.scale.unsqueeze(-2) * self.correlation

    def _correlation_cholesky(self) -> torch.Tensor:
        if self._chol is None:
            chol, info = torch.linalg.cholesky_ex(self.correlation)
            if bool((info != 0).any()):
                raise ValueError(
                    "the kernel correlation of the embeddings is not positive definite even with the "
                    f"nugget {THOMPSON_NUGGET}: the kernel must give a positive semi-definite matrix"
                )
            self._chol = chol
        return self._chol

    def sample_q(self, sample_shape: Sequence[int] = torch.Size()) -> torch.Tensor:
        """Joint posterior draws Q ~ N(μ, σσᵀ ⊙ C) ``[*S, *B, A]`` (global RNG)."""
        shape = torch.Size(sample_shape) + self.batch_shape
        with torch.no_grad():
            z = torch.randn(*shape, self.num_actions, dtype=self.loc.dtype, device=self.loc.device)
            return self.loc + self.scale * (self._correlation_cholesky() @ z.unsqueeze(-1)).squeeze(-1)

    # ------------------------------------------------------------------ actions
    def _as_action(self, index: torch.Tensor) -> torch.Tensor:
        return index.to(self.action_dtype)

    def _as_index(self, value: torch.Tensor) -> torch.Tensor:
        return value.long()

    def sample(self, sample_shape: Sequence[int] = torch.Size()) -> torch.Tensor:
        """Thompson draw: argmax_a of a joint posterior draw of Q (``[*S, *B]``)."""
        return self._as_action(self.sample_q(torch.Size(sample_shape)).argmax(-1))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """argmax_a μ_a - κ σ_a (Eq. 11), ``[*B]``: no RNG."""
        return self._as_action(self.score.argmax(-1))

    @property
    def mode(self) -> torch.Tensor:
        """The deterministic action (see :attr:`deterministic_sample`)."""
        return self.deterministic_sample

    @property
    def mean(self) -> torch.Tensor:
        """The deterministic action (see :attr:`deterministic_sample`), so that
        ``ExplorationType.MEAN`` acts greedily instead of averaging sampled indices."""
        return self.deterministic_sample

    @property
    def support(self):
        return constraints.integer_interval(0, self.num_actions - 1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """log P(action = value) under Thompson sampling: exact for A ≤ 2, quasi-Monte Carlo for A > 2."""
        index = self._as_index(value)
        if self.num_actions == 1:
            return torch.where(index == 0, 0.0, -torch.inf).to(self.loc.dtype).expand(
                torch.broadcast_shapes(index.shape, self.batch_shape))
        if self.num_actions > 2:
            probs = self._win_probabilities()  # [*B, A]
            shape = torch.broadcast_shapes(index.shape, self.batch_shape)
            probs = probs.expand(*shape, self.num_actions)
            valid = (index >= 0) & (index < self.num_actions)
            picked = probs.gather(-1, index.clamp(0, self.num_actions - 1).expand(shape).unsqueeze(-1)).squeeze(-1)
            return torch.where(valid, picked.log(), torch.full_like(picked, -torch.inf))
        corr = self.correlation[..., 0, 1]
        s0, s1 = self.scale[..., 0], self.scale[..., 1]
        sd = (s0 * s0 + s1 * s1 - 2.0 * corr * s0 * s1).clamp_min(torch.finfo(self.loc.dtype).tiny).sqrt()
        z = (self.loc[..., 0] - self.loc[..., 1]) / sd
        lp0, lp1 = torch.special.log_ndtr(z), torch.special.log_ndtr(-z)
        return torch.where(index == 0, lp0, torch.where(index == 1, lp1, torch.full_like(lp0, -torch.inf)))

    def _win_probabilities(self) -> torch.Tensor:
        """P(argmax_a Q = a) ``[*B, A]`` by randomised quasi-Monte Carlo (see :meth:`log_prob`)."""
        engine = torch.quasirandom.SobolEngine(self.num_actions, scramble=True, seed=LOG_PROB_QMC_SEED)
        u = engine.draw(LOG_PROB_QMC_POINTS, dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
        z = torch.special.ndtri(u).to(self.loc.dtype).to(self.loc.device)  # [N, A] standard normals
        with torch.no_grad():
            q = self.loc.unsqueeze(-2) + self.scale.unsqueeze(-2) * (z @ self._correlation_cholesky().mT)  # [*B, N, A]
            wins = torch.nn.functional.one_hot(q.argmax(-1), self.num_actions).to(self.loc.dtype)
            return wins.mean(-2)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        a, e = self.num_actions, self.embedding.shape[-1]
        return type(self)(self.loc.expand(*batch_shape, a), self.scale.expand(*batch_shape, a),
                          self.embedding.expand(*batch_shape, a, e), kernel=self.kernel, kappa=self.kappa,
                          dtype=self.action_dtype, validate_args=False)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(loc: {tuple(self.loc.shape)}, scale: {tuple(self.scale.shape)}, "
                f"embedding: {tuple(self.embedding.shape)}, kappa: {self.kappa:g})")


class OneHotQPosteriorThompson(QPosteriorThompson):
    """:class:`QPosteriorThompson` with one-hot actions ``[*S, *B, A]`` (``event_shape = (A,)``).

    Same draws and deterministic action, encoded one-hot in ``dtype`` (default ``torch.long``, as
    TorchRL's ``OneHotCategorical.mode``); :meth:`log_prob` reads the one-hot value through its argmax,
    as TorchRL's ``OneHotCategorical``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl import OneHotQPosteriorThompson
        >>> dist = OneHotQPosteriorThompson(torch.tensor([0.0, 1.0]), torch.ones(2), torch.zeros(2, 4))
        >>> dist.deterministic_sample
        tensor([0, 1])
        >>> dist.sample((5,)).shape
        torch.Size([5, 2])
    """

    @staticmethod
    def _event_shape_for(loc: torch.Tensor) -> torch.Size:
        return loc.shape[-1:]

    def _as_action(self, index: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.one_hot(index, self.num_actions).to(self.action_dtype)

    def _as_index(self, value: torch.Tensor) -> torch.Tensor:
        return value.long().argmax(-1)

    @property
    def support(self):
        return constraints.one_hot
