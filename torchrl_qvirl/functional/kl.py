"""KL divergences between the implied Gaussian reward posterior and the reward prior (Eq. 10)."""
from __future__ import annotations

import torch

from torchrl_qvirl.functional.checks import check_finite, check_scale, check_symmetric

__all__ = ["gaussian_kl", "gaussian_kl_full", "CHOLESKY_JITTER"]

#: Relative jitter added to covariance diagonals before a Cholesky factorisation.
CHOLESKY_JITTER = 1e-6


def gaussian_kl(
    loc: torch.Tensor,
    scale: torch.Tensor,
    prior_loc: torch.Tensor | float,
    prior_scale: torch.Tensor | float,
) -> torch.Tensor:
    """Elementwise KL( N(loc, scale²) || N(prior_loc, prior_scale²) ), the mean-field term of Eq. 10.

    ``log σ_p - log σ + (σ² + (μ - μ_p)²) / (2 σ_p²) - 1/2``, broadcast over all inputs
    (σ = 0 gives +inf, the KL's limit).

    Raises:
        ValueError: outside :func:`torch.vmap` and ``torch.compile``
            (:mod:`~torchrl_qvirl.functional.checks`), naming the argument: a NaN or ±inf in ``loc`` or
            ``prior_loc``; a negative, NaN or inf ``scale``; a ``prior_scale`` that is not positive and finite.
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import math, torch
        >>> from torchrl_qvirl.functional import gaussian_kl
        >>> kl = gaussian_kl(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.5]), prior_loc=0.0, prior_scale=1.0)
        >>> [round(v, 4) for v in kl.tolist()]              # the prior itself: 0
        [0.0, 0.8181]
        >>> round(math.log(1 / 0.5) + (0.5**2 + 1.0**2) / 2 - 0.5, 4)      # the formula for N(1, 0.5²)
        0.8181
        >>> float(gaussian_kl(torch.zeros(1), torch.zeros(1), 0.0, 1.0))   # σ = 0: the limit +inf
        inf
    """
    check_finite("loc", loc)
    check_finite("prior_loc", prior_loc)  # a number is checked as one (no tensor reduction)
    check_scale("scale", scale)
    check_scale("prior_scale", prior_scale, positive=True)
    prior_loc = torch.as_tensor(prior_loc, dtype=loc.dtype, device=loc.device)
    prior_scale = torch.as_tensor(prior_scale, dtype=loc.dtype, device=loc.device)
    var_ratio = (scale / prior_scale).pow(2)
    mean_term = ((loc - prior_loc) / prior_scale).pow(2)
    return 0.5 * (var_ratio + mean_term - 1.0) - torch.log(scale / prior_scale)


def _cholesky(cov: torch.Tensor, name: str) -> torch.Tensor:
    n = cov.shape[-1]
    eye = torch.eye(n, dtype=cov.dtype, device=cov.device)
    scale = cov.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True).unsqueeze(-1)
    try:
        return torch.linalg.cholesky(cov + CHOLESKY_JITTER * scale * eye)
    except torch.linalg.LinAlgError as err:
        raise ValueError(f"{name} is not positive definite: {err}") from err


def gaussian_kl_full(
    loc: torch.Tensor,
    cov: torch.Tensor,
    prior_loc: torch.Tensor | float,
    prior_cov: torch.Tensor,
) -> torch.Tensor:
    """KL( N(loc, cov) || N(prior_loc, prior_cov) ) for full covariances: the KL of Eq. 10
    without the mean-field approximation ("can be easily accommodated", Sec. 3.4).

    ``½ [ tr(Σ_p⁻¹ Σ) + (μ_p - μ)ᵀ Σ_p⁻¹ (μ_p - μ) - N + log|Σ_p| - log|Σ| ]``.

    Args:
        loc: ``[..., N]``.
        cov: ``[..., N, N]`` symmetric positive definite.
        prior_loc: ``[..., N]`` or a scalar.
        prior_cov: ``[..., N, N]``; for an independent prior pass ``torch.diag_embed(prior_scale**2)``.

    Returns:
        ``[...]`` KL values. A relative jitter (:data:`CHOLESKY_JITTER`) is added to both diagonals.

    Raises:
        ValueError: on mismatched shapes, or a ``cov``/``prior_cov`` that is not positive definite; and,
            outside :func:`torch.vmap` and ``torch.compile`` (:mod:`~torchrl_qvirl.functional.checks`),
            naming the argument: a NaN or ±inf in ``loc``, ``prior_loc``, ``cov`` or ``prior_cov``; a
            ``cov`` or ``prior_cov`` that is not symmetric (the Cholesky factorisation would read only
            its lower triangle).
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import gaussian_kl, gaussian_kl_full
        >>> loc, scale = torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.5])
        >>> full = gaussian_kl_full(loc, torch.diag(scale**2), 0.0, torch.eye(2))    # a diagonal covariance:
        >>> round(float(full), 4), round(float(gaussian_kl(loc, scale, 0.0, 1.0).sum()), 4)   # the mean-field sum
        (0.8181, 0.8181)
        >>> cov = torch.tensor([[1.0, 0.9], [0.9, 1.0]])       # unit variances, correlated: -½ log det = -½ log 0.19
        >>> round(float(gaussian_kl_full(torch.zeros(2), cov, 0.0, torch.eye(2))), 3)
        0.83
    """
    n = loc.shape[-1]
    if cov.shape[-2:] != (n, n) or prior_cov.shape[-2:] != (n, n):
        raise ValueError(
            f"cov {tuple(cov.shape)} and prior_cov {tuple(prior_cov.shape)} must be [..., {n}, {n}]"
        )
    check_finite("loc", loc)
    check_finite("prior_loc", prior_loc)
    prior_loc = torch.as_tensor(prior_loc, dtype=loc.dtype, device=loc.device).expand_as(loc)
    check_symmetric("cov", cov)
    check_symmetric("prior_cov", prior_cov)
    chol_q = _cholesky(cov, "cov")
    chol_p = _cholesky(prior_cov.expand_as(cov), "prior_cov")
    # tr(Σ_p⁻¹ Σ) = ||L_p⁻¹ L_q||_F²
    m = torch.linalg.solve_triangular(chol_p, chol_q, upper=False)
    trace = m.pow(2).sum((-2, -1))
    diff = (prior_loc - loc).unsqueeze(-1)
    z = torch.linalg.solve_triangular(chol_p, diff, upper=False)
    maha = z.pow(2).sum((-2, -1))
    logdet_p = 2.0 * torch.log(chol_p.diagonal(dim1=-2, dim2=-1)).sum(-1)
    logdet_q = 2.0 * torch.log(chol_q.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return 0.5 * (trace + maha - n + logdet_p - logdet_q)
