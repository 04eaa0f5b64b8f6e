"""Reward posterior implied by the Q posterior through the linearised inverse Bellman map (Lemma 1).

Eq. 6 replaces max_a' Q(s', a') by Q(s', â') with â' = argmax_a' μ_Q(s', a'). The reward is then a
linear map of jointly Gaussian Q-values, R = A Q (App. A, Eq. 12-14), so R is Gaussian with
mean A μ_Q and covariance A Σ_Q Aᵀ. (Eq. 8 as printed is garbled; these are derived from App. A.)
"""
from __future__ import annotations

import torch

from torchrl_qvirl.functional.checks import (
    VARIANCE_MAX,
    check_correlation,
    check_finite,
    check_flags,
    check_scale,
    check_symmetric,
    check_transition,
)

__all__ = [
    "reward_moments",
    "transition_reward_covariance",
    "tabular_reward_moments",
    "greedy_next_index",
    "VARIANCE_EPS",
]

#: Floor on the implied reward variance: Var R = σ² - 2γσσ'k + γ²σ'² can reach 0 exactly when
#: k = 1 and σ = γσ', where log σ_R (in the KL) would be -inf.
VARIANCE_EPS = 1e-8


def _check_gamma(gamma) -> None:
    """γ must be a number in [0, 1) (Lemma 1's inverse Bellman map diverges at γ = 1)."""
    if isinstance(gamma, torch.Tensor):
        return  # a traced/batched γ: checked where it was made
    if not 0.0 <= float(gamma) < 1.0:  # also False for NaN
        raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")


def _continuation(gamma: float, terminated: torch.Tensor, like: torch.Tensor, name: str = "terminated") -> torch.Tensor:
    """γ·(1 - terminated), shaped like ``like``."""
    _check_gamma(gamma)
    terminated = torch.as_tensor(terminated, device=like.device)
    if terminated.shape != like.shape:
        raise ValueError(
            f"{name} has shape {tuple(terminated.shape)}, expected {tuple(like.shape)}"
        )
    check_flags(name, terminated)
    return gamma * (~terminated.bool()).to(like.dtype)


def _bounded_variance(var: torch.Tensor, *, matrix: bool = False) -> torch.Tensor:
    """Reward variances floored at :data:`VARIANCE_EPS` and capped at
    :data:`~torchrl_qvirl.functional.checks.VARIANCE_MAX`, the same bounds for every function here.

    With ``matrix``, ``var`` is a covariance ``[..., n, n]``: its diagonal is bounded so and its other
    entries are capped at ±VARIANCE_MAX (so ``diag(cov)`` equals the bounded variances). Values within
    the bounds pass unchanged, bit for bit, with their gradient.
    """
    if not matrix:
        return var.clamp(VARIANCE_EPS, VARIANCE_MAX)
    capped = var.clamp(-VARIANCE_MAX, VARIANCE_MAX)
    return torch.diagonal_scatter(capped, capped.diagonal(dim1=-2, dim2=-1).clamp_min(VARIANCE_EPS), dim1=-2, dim2=-1)


def _q_covariance(scale: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
    """Σ_Q = σσᵀ ⊙ K, ``[..., n, n]`` from ``scale`` ``[..., n]`` and ``corr`` ``[..., n, n]``; the
    product σσ' is capped at VARIANCE_MAX before the kernel multiplies it, so σ beyond 1.8e19 (σσ'
    overflowing float32) gives no inf · 0 = NaN where k = 0, and the products with A stay finite."""
    return (scale.unsqueeze(-1) * scale.unsqueeze(-2)).clamp_max(VARIANCE_MAX) * corr


def reward_moments(
    q_loc: torch.Tensor,
    q_scale: torch.Tensor,
    next_q_loc: torch.Tensor,
    next_q_scale: torch.Tensor,
    cross_corr: torch.Tensor,
    gamma: float,
    terminated: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Moments of R(s, a) ≈ Q(s, a) - γ Q(s', â') for sampled transitions (Eq. 15, Lemma 1, App. B.1).

    With c = γ·(1 - terminated) (a terminated transition has R = Q(s, a))::

        μ_R  = μ_Q(s, a) - c μ_Q(s', â')
        σ_R² = σ² - 2 c σ σ' k + c² σ'²        (A Σ Aᵀ with A = [1, -c])

    evaluated as ``(σ - cσ')² + 2cσσ'(1 - k)`` (non-negative, no cancellation), floored at
    :data:`VARIANCE_EPS` and capped at :data:`~torchrl_qvirl.functional.checks.VARIANCE_MAX`
    (the bounds of :func:`transition_reward_covariance` and :func:`tabular_reward_moments` too).

    Args:
        q_loc, q_scale: μ_Q(s, a), σ_Q(s, a) of the taken action, ``[...]``.
        next_q_loc, next_q_scale: μ_Q(s', â'), σ_Q(s', â') at the greedy next action, ``[...]``.
        cross_corr: k(e(s, a), e(s', â')), ``[...]``.
        gamma: discount γ in [0, 1).
        terminated: ``[...]`` bool (or 0/1 numbers).

    Returns:
        ``(r_loc, r_scale)``, each ``[...]``.

    Raises:
        ValueError: on a ``terminated`` of another shape, or γ outside [0, 1); and, outside
            :func:`torch.vmap` and ``torch.compile`` (:mod:`~torchrl_qvirl.functional.checks`), naming the
            argument: a NaN or ±inf in ``q_loc`` or ``next_q_loc``; a negative, NaN or inf ``q_scale`` or
            ``next_q_scale``; ``cross_corr`` outside [−1, 1]; a ``terminated`` value other than 0/1.
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import reward_moments
        >>> r_loc, r_scale = reward_moments(
        ...     q_loc=torch.tensor([1.0, 1.0]), q_scale=torch.tensor([0.5, 0.5]),
        ...     next_q_loc=torch.tensor([2.0, 2.0]), next_q_scale=torch.tensor([0.5, 0.5]),
        ...     cross_corr=torch.ones(2), gamma=0.5, terminated=torch.tensor([False, True]))
        >>> r_loc.tolist()                 # 1 - 0.5·2; a terminated transition: R = Q(s, a)
        [0.0, 1.0]
        >>> [round(v, 4) for v in r_scale.tolist()]    # |0.5 - 0.5·0.5| (k = 1); terminated: σ_Q(s, a)
        [0.25, 0.5]
    """
    c = _continuation(gamma, terminated, q_loc)
    check_finite("q_loc", q_loc)
    check_finite("next_q_loc", next_q_loc)
    check_scale("q_scale", q_scale)
    check_scale("next_q_scale", next_q_scale)
    check_correlation("cross_corr", cross_corr)
    r_loc = q_loc - c * next_q_loc
    one_minus_k = (1.0 - cross_corr).clamp_min(0.0)
    # inf · 0 (σσ' overflowing where k = 1) is NaN: read as 0, and the cap keeps σ_R finite; finite
    # inputs give the plain product's value and gradient, bit for bit
    cross = torch.nan_to_num(2.0 * c * q_scale * next_q_scale * one_minus_k, nan=0.0)
    var = (q_scale - c * next_q_scale).pow(2) + cross
    return r_loc, _bounded_variance(var).sqrt()


def transition_reward_covariance(
    q_scale: torch.Tensor,
    next_q_scale: torch.Tensor,
    joint_corr: torch.Tensor,
    gamma: float,
    terminated: torch.Tensor,
) -> torch.Tensor:
    """Full covariance of the rewards of a batch of B transitions (App. A applied to a batch).

    Q = [Q(s_i, a_i)]_i ⊕ [Q(s'_i, â'_i)]_i is 2B-dimensional Gaussian with covariance
    Σ = σσᵀ ⊙ K, and R = A Q with A = [I_B, -diag(c)], c_i = γ(1 - terminated_i).

    Args:
        q_scale, next_q_scale: ``[B]``.
        joint_corr: ``[2B, 2B]`` symmetric kernel matrix over the embeddings of (s_i, a_i) then (s'_i, â'_i).
        gamma: discount γ in [0, 1).
        terminated: ``[B]`` bool (or 0/1 numbers).

    Returns:
        ``[B, B]`` covariance of R: variances bounded as in :func:`reward_moments` (floored at
        :data:`VARIANCE_EPS`, capped at VARIANCE_MAX), covariances capped at ±VARIANCE_MAX.

    Raises:
        ValueError: on a ``terminated`` of another shape, or γ outside [0, 1); and, outside
            :func:`torch.vmap` and ``torch.compile`` (:mod:`~torchrl_qvirl.functional.checks`), naming the
            argument: a negative, NaN or inf ``q_scale`` or ``next_q_scale``; ``joint_corr`` outside
            [−1, 1] or not symmetric; a ``terminated`` value other than 0/1.
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import transition_reward_covariance
        >>> cov = transition_reward_covariance(torch.ones(2), torch.ones(2), joint_corr=torch.eye(4), gamma=0.5,
        ...                                    terminated=torch.tensor([False, True]))
        >>> cov.tolist()                   # independent Q-values: 1 + 0.5²; terminated: 1
        [[1.25, 0.0], [0.0, 1.0]]
    """
    c = _continuation(gamma, terminated, q_scale)
    check_scale("q_scale", q_scale)
    check_scale("next_q_scale", next_q_scale)
    check_correlation("joint_corr", joint_corr)
    check_symmetric("joint_corr", joint_corr, magnitude=1.0)
    a_mat = torch.cat([torch.diag_embed(torch.ones_like(c)), torch.diag_embed(-c)], dim=-1)
    cov_q = _q_covariance(torch.cat([q_scale, next_q_scale], dim=-1), joint_corr)
    return _bounded_variance(a_mat @ cov_q @ a_mat.transpose(-2, -1), matrix=True)


def greedy_next_index(q_loc: torch.Tensor) -> torch.Tensor:
    """Flat (s·A + â(s)) index of the greedy action â(s) = argmax_a μ_Q(s, a) of every state, ``[S]``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import greedy_next_index
        >>> q_loc = torch.tensor([[0.0, 2.0, 1.0], [3.0, 0.0, 1.0]])    # S = 2 states, A = 3 actions
        >>> greedy_next_index(q_loc)                                    # 0·3 + 1 and 1·3 + 0
        tensor([1, 3])
    """
    num_states, num_actions = q_loc.shape
    arange = torch.arange(num_states, device=q_loc.device)
    return arange * num_actions + q_loc.argmax(-1)


def tabular_reward_moments(
    q_loc: torch.Tensor,
    q_scale: torch.Tensor,
    corr: torch.Tensor,
    transition: torch.Tensor,
    gamma: float,
    terminal: torch.Tensor,
    return_cov: bool = False,
):
    """Lemma 1 with known dynamics for a finite MDP (Eq. 6-8, App. A).

    R(s, a) = Q(s, a) - γ (1 - terminal(s)) Σ_s' P(s'|s, a) Q(s', π̂(s')), i.e. R = A Q over the
    flattened S·A vector with A = I - γ diag(1 - terminal) P Sel, Sel selecting (s', π̂(s')).

    Args:
        q_loc, q_scale: ``[S, A]``.
        corr: ``[S·A, S·A]`` symmetric kernel correlations of all (s, a) pairs (row-major s·A + a).
        transition: P[s, a, s'], ``[S, A, S]``: entries ≥ 0, every row P[s, a, :] summing to 1.
        gamma: discount γ in [0, 1).
        terminal: ``[S]`` bool (or 0/1 numbers); a terminal state has R(s, a) = Q(s, a).
        return_cov: also return the ``[S·A, S·A]`` covariance A Σ_Q Aᵀ.

    Returns:
        ``(r_loc [S, A], r_scale [S, A])`` or ``(r_loc, r_scale, r_cov)``; variances bounded as in
        :func:`reward_moments` (floored at :data:`VARIANCE_EPS`, capped at VARIANCE_MAX; ``diag(r_cov)``
        equals ``r_scale²``), covariances capped at ±VARIANCE_MAX.

    Raises:
        ValueError: on mismatched shapes, or γ outside [0, 1); and, outside :func:`torch.vmap` and
            ``torch.compile`` (:mod:`~torchrl_qvirl.functional.checks`), naming the argument: a NaN or
            ±inf in ``q_loc``; a negative, NaN or inf ``q_scale``; ``corr`` outside [−1, 1] or not
            symmetric; a ``transition`` with negative entries or rows not summing to 1 (up to
            TRANSITION_TOLERANCE); a ``terminal`` value other than 0/1.
        NonFiniteValueError: (a ``ValueError``) when the bad value is a NaN or ±inf.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import tabular_reward_moments
        >>> transition = torch.zeros(2, 2, 2)
        >>> transition[:, :, 1] = 1.0                  # both actions lead to state 1, which is terminal
        >>> r_loc, r_scale, r_cov = tabular_reward_moments(
        ...     torch.tensor([[1.0, 0.0], [2.0, 3.0]]), torch.ones(2, 2), torch.eye(4), transition, gamma=0.5,
        ...     terminal=torch.tensor([False, True]), return_cov=True)
        >>> r_loc.tolist()                             # R(0, a) = Q(0, a) - 0.5·max_a' Q(1, a'); R(1, a) = Q(1, a)
        [[-0.5, -1.5], [2.0, 3.0]]
        >>> (r_scale**2).tolist()                      # 1 + 0.5² at state 0
        [[1.25, 1.25], [1.0, 1.0]]
        >>> r_cov.shape, r_cov[0, 1].item()            # both rewards of state 0 share -0.5·Q(1, 1)
        (torch.Size([4, 4]), 0.25)
    """
    num_states, num_actions = q_loc.shape
    n = num_states * num_actions
    if transition.shape != (num_states, num_actions, num_states):
        raise ValueError(
            f"transition must be [S, A, S] = {(num_states, num_actions, num_states)}, "
            f"got {tuple(transition.shape)}"
        )
    if corr.shape != (n, n):
        raise ValueError(f"corr must be [S·A, S·A] = {(n, n)}, got {tuple(corr.shape)}")
    if terminal.shape != (num_states,):
        raise ValueError(f"terminal must be [S] = ({num_states},), got {tuple(terminal.shape)}")
    cont = _continuation(gamma, terminal, q_loc[:, 0], name="terminal")  # [S]
    check_finite("q_loc", q_loc)
    check_scale("q_scale", q_scale)
    check_correlation("corr", corr)
    check_symmetric("corr", corr, magnitude=1.0)
    check_transition("transition", transition)
    p_flat = transition.to(q_loc.dtype).reshape(n, num_states) * cont.repeat_interleave(num_actions).unsqueeze(-1)
    select = torch.nn.functional.one_hot(greedy_next_index(q_loc.detach()), n).to(q_loc.dtype)
    a_mat = torch.eye(n, dtype=q_loc.dtype, device=q_loc.device) - p_flat @ select
    q_flat = q_loc.reshape(n)
    s_flat = q_scale.reshape(n)
    r_loc = a_mat @ q_flat
    a_cov = a_mat @ _q_covariance(s_flat, corr)
    var = _bounded_variance((a_cov * a_mat).sum(-1))
    out = (r_loc.reshape(num_states, num_actions), var.sqrt().reshape(num_states, num_actions))
    if return_cov:
        return out + (_bounded_variance(a_cov @ a_mat.T, matrix=True),)
    return out
