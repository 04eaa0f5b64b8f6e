"""Boltzmann likelihood of an action under a Gaussian posterior over Q-values (Eq. 9)."""
from __future__ import annotations

import math

import torch

from torchrl_qvirl.functional.checks import (
    VARIANCE_MAX,
    check_alpha,
    check_correlation,
    check_finite,
    check_index,
    check_scale,
    check_symmetric,
)

__all__ = ["meanfield_log_prob", "meanfield_log_prob_at", "PROBIT_CONSTANT"]

#: 3 / pi^2: the variance scaling of Lu et al. (2021)'s mean-field softmax approximation.
PROBIT_CONSTANT = 3.0 / math.pi**2


def meanfield_log_prob(
    loc: torch.Tensor,
    scale: torch.Tensor,
    corr: torch.Tensor,
    alpha: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """log p(a | s) for every action a under Q(s, ·) ~ N(loc, diag(scale) corr diag(scale)).

    Eq. 9 (mean-field approximation of Lu et al., 2021)::

        p(a|s) ≈ [ Σ_a' exp( -α (μ_a - μ_a') / sqrt(1 + 3π⁻² α² v_aa') ) ]⁻¹
        v_aa' = σ_a² + σ_a'² - 2 σ_a σ_a' k_aa'

    computed as ``-logsumexp`` over a'. ``v`` is evaluated as
    ``(σ_a - σ_a')² + 2 σ_a σ_a' (1 - k_aa')`` so it stays non-negative without
    cancellation when σ → 0 or k → 1, and capped at :data:`~torchrl_qvirl.functional.checks.VARIANCE_MAX`
    (σ up to float32's range gives finite values, not NaN). With α ≤
    :data:`~torchrl_qvirl.functional.checks.ALPHA_MAX` every finite input gives finite values (or -inf).

    Args:
        loc: μ_Q, ``[..., A]``.
        scale: σ_Q ≥ 0, ``[..., A]``.
        corr: kernel correlations k(e_a, e_a'), ``[..., A, A]`` (symmetric, diagonal 1).
        alpha: Boltzmann rationality α in (0, ALPHA_MAX]: a number, or a tensor broadcastable to
            ``[..., A]`` (e.g. a 0-d draw of an inferred α).

    Returns:
        ``[..., A]`` log-probabilities of every action; they sum (in prob space)
        to ≈ 1 but not exactly, as the approximation is not normalised.

    Raises:
        ValueError: on mismatched shapes; and, outside :func:`torch.vmap` and ``torch.compile``
            (:mod:`~torchrl_qvirl.functional.checks`), naming the argument: a NaN or ±inf in ``loc``;
            a negative, NaN or inf ``scale``; ``corr`` outside [−1, 1] or not symmetric; α outside
            (0, ALPHA_MAX] (or NaN).
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import meanfield_log_prob
        >>> loc, corr = torch.tensor([[1.0, 0.0, -1.0]]), torch.eye(3).expand(1, 3, 3)
        >>> certain = meanfield_log_prob(loc, torch.zeros(1, 3), corr, alpha=2.0)   # σ = 0: softmax(α μ)
        >>> torch.allclose(certain, torch.log_softmax(2.0 * loc, -1))
        True
        >>> uncertain = meanfield_log_prob(loc, torch.ones(1, 3), corr, alpha=2.0)  # σ > 0 flattens p(a | s)
        >>> uncertain.shape, bool(uncertain[0, 0] < certain[0, 0]), bool(uncertain[0, 2] > certain[0, 2])
        (torch.Size([1, 3]), True, True)
    """
    if loc.shape != scale.shape:
        raise ValueError(f"loc {tuple(loc.shape)} and scale {tuple(scale.shape)} must match")
    if corr.shape[-2:] != loc.shape[-1:] * 2:
        raise ValueError(
            f"corr must be [..., A, A] with A={loc.shape[-1]}, got {tuple(corr.shape)}"
        )
    check_alpha(alpha)
    check_finite("loc", loc)
    check_scale("scale", scale)
    check_correlation("corr", corr)
    check_symmetric("corr", corr, magnitude=1.0)
    mu_diff = loc.unsqueeze(-1) - loc.unsqueeze(-2)  # [..., a, a'] = μ_a - μ_a'
    s_a, s_b = scale.unsqueeze(-1), scale.unsqueeze(-2)
    one_minus_k = (1.0 - corr).clamp_min(0.0)
    # inf · 0 (σσ' overflowing where k = 1) is NaN: read as 0. Forward and gradient of finite inputs are
    # those of the plain product, bit for bit (a `where` on k = 1 would drop the gradient that reaches
    # the embeddings where k rounds to exactly 1 for nearly equal embeddings).
    cross = torch.nan_to_num(2.0 * s_a * s_b * one_minus_k, nan=0.0)
    pair_var = ((s_a - s_b).pow(2) + cross).clamp_max(VARIANCE_MAX)
    denom = torch.sqrt(1.0 + PROBIT_CONSTANT * alpha**2 * pair_var)
    return -torch.logsumexp(-alpha * mu_diff / denom, dim=-1)


def meanfield_log_prob_at(
    loc: torch.Tensor,
    scale: torch.Tensor,
    corr_row: torch.Tensor,
    index: torch.Tensor,
    alpha: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Eq. 9's log p(a | s) for one action a = ``index`` per row: the ``index`` row of
    :func:`meanfield_log_prob` in O(A) instead of O(A²) (each row only needs the pairs (a, ·)).

    Args:
        loc, scale: ``[..., A]``.
        corr_row: k(e_a, e_a') for the chosen a against every a', ``[..., A]`` (1 at a' = a).
        index: ``[...]`` index of a: integers in [0, A) (an integer dtype, or floats with integral values).
        alpha: Boltzmann rationality α in (0, ALPHA_MAX]: a number, or a tensor broadcastable to
            ``[..., A]`` (e.g. a 0-d draw of an inferred α).

    Returns:
        ``[...]`` log p(a | s).

    Raises:
        ValueError: on mismatched shapes; and, outside :func:`torch.vmap` and ``torch.compile``, naming
            the argument: a NaN or ±inf in ``loc``; a negative, NaN or inf ``scale``; ``corr_row``
            outside [−1, 1]; an ``index`` that is fractional or outside [0, A); α outside (0, ALPHA_MAX].
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import meanfield_log_prob, meanfield_log_prob_at
        >>> loc, scale = torch.tensor([[1.0, 0.0, -1.0], [0.0, 2.0, 1.0]]), torch.ones(2, 3)
        >>> corr = torch.eye(3).expand(2, 3, 3)
        >>> index = torch.tensor([0, 2])                                  # the demonstrated action of each row
        >>> at = meanfield_log_prob_at(loc, scale, corr[torch.arange(2), index], index)
        >>> at.shape, torch.allclose(at, meanfield_log_prob(loc, scale, corr)[torch.arange(2), index])
        (torch.Size([2]), True)
    """
    if loc.shape != scale.shape or corr_row.shape != loc.shape:
        raise ValueError(f"loc {tuple(loc.shape)}, scale {tuple(scale.shape)} and corr_row {tuple(corr_row.shape)} must match")
    if index.shape != loc.shape[:-1]:
        raise ValueError(f"index must be {tuple(loc.shape[:-1])}, got {tuple(index.shape)}")
    check_alpha(alpha)
    check_finite("loc", loc)
    check_scale("scale", scale)
    check_correlation("corr_row", corr_row)
    check_index("index", index, loc.shape[-1])
    idx = index.long().unsqueeze(-1)
    mu_a, s_a = loc.gather(-1, idx), scale.gather(-1, idx)
    one_minus_k = (1.0 - corr_row).clamp_min(0.0)
    cross = torch.nan_to_num(2.0 * s_a * scale * one_minus_k, nan=0.0)  # as in meanfield_log_prob
    pair_var = ((s_a - scale).pow(2) + cross).clamp_max(VARIANCE_MAX)
    denom = torch.sqrt(1.0 + PROBIT_CONSTANT * alpha**2 * pair_var)
    return -torch.logsumexp(-alpha * (mu_a - loc) / denom, dim=-1)
