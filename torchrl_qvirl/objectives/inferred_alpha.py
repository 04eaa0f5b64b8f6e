"""Inferred rationality (``QVIRLLoss(alpha="learn")``): a log-normal variational posterior q(α) trained with
the Q posterior, its prior, and the argument checks of ``alpha``."""
from __future__ import annotations

import math

import torch

from torchrl_qvirl.functional import ALPHA_MAX, gaussian_kl

__all__ = ["ALPHA_DEFAULTS", "ALPHA_INIT_SCALE", "InferredAlphaMixin"]

#: Defaults of the ``alpha="learn"`` keyword arguments: prior LogNormal(0, 1²) (median α = 1, 90 %
#: of its mass in [0.19, 5.2]) and q(α) initialised at median 1.
ALPHA_DEFAULTS = {"alpha_prior_loc": 0.0, "alpha_prior_scale": 1.0, "alpha_init": 1.0}
#: Initial std s of log α under q(α) (``log_alpha_log_scale = log ALPHA_INIT_SCALE``).
ALPHA_INIT_SCALE = 0.1


def _check_alpha(alpha, **alpha_kwargs) -> bool:
    """Validate ``alpha`` (a number in (0, :data:`~torchrl_qvirl.functional.ALPHA_MAX`] or ``"learn"``) and the ``alpha="learn"`` keyword arguments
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
        if value > ALPHA_MAX:
            raise ValueError(f"alpha must be at most ALPHA_MAX = {ALPHA_MAX:g} (beyond it Eq. 9 overflows float32 "
                             f"and the demonstrator is greedy to float precision), got {alpha!r}")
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


class InferredAlphaMixin:
    """q(α) = LogNormal(m, s²) of :class:`~torchrl_qvirl.objectives.QVIRLLoss` with ``alpha="learn"`` (its
    attributes ``learn_alpha``, ``alpha``, ``log_alpha_loc``, ``log_alpha_log_scale``, ``alpha_prior_*``)."""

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
