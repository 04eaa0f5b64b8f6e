"""Planning on finite (tabular) MDPs: exact, differentiable optimal Q-values.

Conventions (the Bellman optimality equation; paper Eq. 5 is its inverse):

    Q(s, a) = R(s, a) + gamma * (1 - terminal[s]) * sum_s' P(s'|s, a) max_a' Q(s', a')

i.e. the reward is collected in the state the agent acts from, and acting from
a terminal state yields ``Q(s, a) = R(s, a)`` with no continuation. All
functions are plain torch and differentiable w.r.t. the reward, so they can be
used inside gradient-based MCMC (``torchrl_qvirl.reference.mcmc``).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

__all__ = [
    "value_iteration",
    "value_iteration_num_iters",
    "optimal_q",
    "boltzmann_log_likelihood",
    "greedy_policy",
]

#: Default relative tolerance of :func:`value_iteration`: after ``n`` sweeps the
#: sup-norm error is at most ``gamma**n / (1 - gamma) * max|R|``; ``n`` is chosen
#: so that this bound is below ``VALUE_ITERATION_TOL * max|R|``.
VALUE_ITERATION_TOL = 1e-8
GradientMode = Literal["unrolled", "implicit"]
#: Cap on policy-iteration rounds (it converges in a handful on these MDPs).
POLICY_ITERATION_MAX_ITERS = 100
#: Relative slack under which policy improvement keeps the current action (avoids tie cycling).
POLICY_ITERATION_RTOL = 1e-12


def value_iteration_num_iters(gamma: float, tol: float = VALUE_ITERATION_TOL) -> int:
    """Number of sweeps ``n`` with ``gamma**n / (1 - gamma) <= tol`` (at least 1).

    Examples:
        >>> from torchrl_qvirl.planning import value_iteration_num_iters
        >>> value_iteration_num_iters(0.8), value_iteration_num_iters(0.8, tol=1e-3)
        (90, 39)
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    if gamma == 0.0:
        return 1
    return max(1, math.ceil(math.log(tol * (1.0 - gamma)) / math.log(gamma)))


def _bellman_operands(
    transition: Tensor, reward: Tensor, terminal: Tensor, gamma: float, state_reward: bool | None = None
) -> tuple[Tensor, Tensor]:
    """Validate shapes; return ``R`` as ``[..., S, A]`` and ``gamma (1 - terminal[s]) P(s'|s, a)`` ``[S, A, S]``."""
    if transition.ndim != 3:
        raise ValueError(f"transition must be [S, A, S], got {tuple(transition.shape)}")
    num_states, num_actions, _ = transition.shape
    fits_state = reward.shape[-1:] == (num_states,)
    fits_state_action = reward.ndim >= 2 and reward.shape[-2:] == (num_states, num_actions)
    if state_reward is None:
        if fits_state and fits_state_action:
            raise ValueError(
                f"reward of shape {tuple(reward.shape)} is ambiguous (S = A = {num_states}): "
                "pass state_reward=True ([..., S]) or False ([..., S, A])"
            )
        state_reward = fits_state
    if state_reward and fits_state:
        reward_sa = reward.unsqueeze(-1).expand(*reward.shape, num_actions)
    elif not state_reward and fits_state_action:
        reward_sa = reward
    else:
        raise ValueError(
            f"reward must be [..., {num_states}] or [..., {num_states}, {num_actions}], "
            f"got {tuple(reward.shape)}"
        )
    if terminal.shape != (num_states,):
        raise ValueError(f"terminal must be [{num_states}], got {tuple(terminal.shape)}")
    dtype = torch.promote_types(reward_sa.dtype, transition.dtype)
    continuation = (~terminal.to(torch.bool)).to(dtype)
    discounted = gamma * continuation[:, None, None] * transition.to(dtype)
    return reward_sa.to(dtype), discounted


def value_iteration(
    transition: Tensor,
    reward: Tensor,
    terminal: Tensor,
    gamma: float,
    num_iters: int | None = None,
    tol: float = VALUE_ITERATION_TOL,
    gradient: GradientMode = "unrolled",
    state_reward: bool | None = None,
) -> Tensor:
    """Optimal Q-values by a fixed number of (differentiable) Bellman sweeps.

    Args:
        transition: ``[S, A, S]`` transition probabilities ``P(s'|s, a)``.
        reward: ``[..., S]`` state-only reward (broadcast over actions) or
            ``[..., S, A]`` state-action reward; leading dims are a batch
            (e.g. ``[K, S]`` for ``K`` posterior samples).
        terminal: ``[S]`` bool; ``Q(s, a) = R(s, a)`` for terminal ``s``.
        gamma: discount factor in ``[0, 1)``.
        num_iters: number of sweeps; default from ``tol`` via
            :func:`value_iteration_num_iters` (e.g. 90 for ``gamma = 0.8``).
        tol: relative sup-norm tolerance used when ``num_iters`` is None.
        gradient: ``"unrolled"`` backpropagates through every sweep;
            ``"implicit"`` runs the sweeps without a graph and differentiates
            the fixed point ``Q = R + gamma M_pi Q`` exactly,
            ``dQ/dR = (I - gamma M_pi)^{-1}`` with ``pi`` greedy in ``Q``
            (same gradient up to the ``tol`` truncation, ~3x cheaper on the
            3x3 gridworld; first order only).
        state_reward: whether ``reward`` is ``[..., S]`` (True) or
            ``[..., S, A]`` (False); None infers it from the shape (an error
            when ambiguous, i.e. ``S == A``).

    Returns:
        ``[..., S, A]`` optimal Q, same dtype as the promoted reward/transition.

    Examples:
        >>> import torch
        >>> transition = torch.zeros(2, 2, 2)        # state 0: action 0 stays, action 1 moves to the goal 1
        >>> transition[0, 0, 0] = transition[0, 1, 1] = transition[1, :, 1] = 1.0
        >>> terminal = torch.tensor([False, True])
        >>> reward = torch.tensor([0.0, 1.0])         # state-only: 1 at the goal
        >>> from torchrl_qvirl.planning import value_iteration
        >>> value_iteration(transition, reward, terminal, gamma=0.9)   # Q(0, stay) = 0.9 * 0.9, Q(0, go) = 0.9
        tensor([[0.8100, 0.9000],
                [1.0000, 1.0000]])
        >>> value_iteration(transition, torch.stack([reward, 2 * reward]), terminal, gamma=0.9,
        ...                 state_reward=True).shape   # a batch [K=2, S] of rewards (S = A here: say which)
        torch.Size([2, 2, 2])
    """
    if num_iters is None:
        num_iters = value_iteration_num_iters(gamma, tol)
    reward_sa, discounted = _bellman_operands(transition, reward, terminal, gamma, state_reward)
    if gradient == "unrolled":
        return _bellman_sweeps(discounted, reward_sa, num_iters)
    if gradient == "implicit":
        return _ImplicitOptimalQ.apply(reward_sa, discounted, num_iters)
    raise ValueError(f"gradient must be 'unrolled' or 'implicit', got {gradient!r}")


def _bellman_sweeps(discounted: Tensor, reward_sa: Tensor, num_iters: int) -> Tensor:
    """``num_iters`` sweeps ``Q <- R + discounted @ max_a Q`` from ``Q = R``."""
    num_states, num_actions, _ = discounted.shape
    # [S', S * A] so that value [..., S'] @ it gives the continuation [..., S * A].
    discounted_t = discounted.reshape(num_states * num_actions, num_states).t()
    q = reward_sa
    for _ in range(num_iters):
        value = q.amax(-1)  # [..., S']
        q = reward_sa + (value @ discounted_t).reshape(reward_sa.shape)
    return q


def _fixed_point_backward(q: Tensor, discounted: Tensor, grad_q: Tensor) -> Tensor:
    """Exact vector-Jacobian product of ``Q*(R)`` at the Bellman fixed point.

    With ``pi`` greedy in ``q``, ``Q = R + D V`` and ``V = R_pi + D_pi V``
    (``D = gamma (1 - terminal) P``, ``D_pi[s, t] = D[s, pi(s), t]``), so
    ``grad_R = grad_Q + scatter_pi((I - D_pi)^{-T} D^T grad_Q)``: one ``S x S`` solve.
    """
    num_states = discounted.shape[0]
    policy = q.argmax(-1)  # [..., S]
    d_pi = discounted[torch.arange(num_states, device=q.device), policy]  # [..., S, S]
    eye = torch.eye(num_states, dtype=q.dtype, device=q.device)
    back = torch.einsum("sat,...sa->...t", discounted, grad_q)  # [..., S]
    through_value = torch.linalg.solve((eye - d_pi).transpose(-1, -2), back.unsqueeze(-1))  # [..., S, 1]
    return grad_q + torch.zeros_like(grad_q).scatter(-1, policy.unsqueeze(-1), through_value)


class _ImplicitOptimalQ(torch.autograd.Function):
    """Value-iteration forward, implicit-function-theorem backward."""

    @staticmethod
    def forward(ctx, reward_sa: Tensor, discounted: Tensor, num_iters: int) -> Tensor:
        q = _bellman_sweeps(discounted, reward_sa, num_iters)
        ctx.save_for_backward(q, discounted)
        return q

    @staticmethod
    def backward(ctx, grad_q: Tensor):
        q, discounted = ctx.saved_tensors
        return _fixed_point_backward(q, discounted, grad_q), None, None


def _policy_iteration(discounted: Tensor, reward_sa: Tensor, policy: Tensor | None, max_iters: int) -> Tensor:
    """Howard's policy iteration; exact ``Q*`` ``[..., S, A]`` (no autograd graph)."""
    num_states, num_actions, _ = discounted.shape
    batch = reward_sa.shape[:-2]
    if policy is None:
        policy = reward_sa.argmax(-1)
    policy = policy.expand(*batch, num_states)
    eye = torch.eye(num_states, dtype=reward_sa.dtype, device=reward_sa.device)
    scale = 1.0 + reward_sa.abs().amax()
    for _ in range(max_iters):
        # Policy evaluation on states: V = (I - P_pi)^{-1} R_pi, P_pi[s, t] = discounted[s, pi(s), t].
        p_pi = discounted[torch.arange(num_states, device=policy.device), policy]  # [..., S, S]
        r_pi = reward_sa.gather(-1, policy.unsqueeze(-1))  # [..., S, 1]
        value = torch.linalg.solve(eye - p_pi, r_pi).squeeze(-1)  # [..., S]
        q = reward_sa + torch.einsum("sat,...t->...sa", discounted, value)
        # Improvement; keep the current action unless another is better by more than rounding.
        keep = q.gather(-1, policy.unsqueeze(-1)).squeeze(-1) >= q.amax(-1) - POLICY_ITERATION_RTOL * scale
        new_policy = torch.where(keep, policy, q.argmax(-1))
        if torch.equal(new_policy, policy):
            return q
        policy = new_policy
    raise RuntimeError(f"policy iteration did not converge in {max_iters} iterations")


class _PolicyIterationQ(torch.autograd.Function):
    """Policy-iteration forward, implicit-function-theorem backward."""

    @staticmethod
    def forward(ctx, reward_sa: Tensor, discounted: Tensor, policy: Tensor | None, max_iters: int) -> Tensor:
        q = _policy_iteration(discounted, reward_sa, policy, max_iters)
        ctx.save_for_backward(q, discounted)
        return q

    @staticmethod
    def backward(ctx, grad_q: Tensor):
        q, discounted = ctx.saved_tensors
        return _fixed_point_backward(q, discounted, grad_q), None, None, None


def optimal_q(
    transition: Tensor,
    reward: Tensor,
    terminal: Tensor,
    gamma: float,
    initial_policy: Tensor | None = None,
    max_iters: int = POLICY_ITERATION_MAX_ITERS,
    state_reward: bool | None = None,
) -> Tensor:
    """Exact optimal Q-values by policy iteration, with the exact (implicit) gradient.

    Same conventions and shapes as :func:`value_iteration` (reward ``[..., S]``
    or ``[..., S, A]``), but solves the Bellman optimality equation to
    machine precision with a few ``S x S`` linear solves. ``initial_policy``
    (``[S]`` or ``[..., S]`` int64, e.g. the greedy policy of a nearby reward)
    warm-starts the iteration; inside MCMC this usually means one solve.
    ``state_reward`` as in :func:`value_iteration`.

    Returns:
        ``[..., S, A]`` ``Q*``; differentiable w.r.t. ``reward`` (first order).

    Examples:
        >>> import torch
        >>> transition = torch.zeros(2, 2, 2)        # state 0: action 0 stays, action 1 moves to the goal 1
        >>> transition[0, 0, 0] = transition[0, 1, 1] = transition[1, :, 1] = 1.0
        >>> terminal = torch.tensor([False, True])
        >>> reward = torch.tensor([0.0, 1.0])         # state-only: 1 at the goal
        >>> from torchrl_qvirl.planning import optimal_q
        >>> reward = reward.requires_grad_()
        >>> q = optimal_q(transition, reward, terminal, gamma=0.9)
        >>> q.detach()
        tensor([[0.8100, 0.9000],
                [1.0000, 1.0000]])
        >>> q[0, 1].backward()                        # Q(0, go) = R(0) + gamma R(1)
        >>> reward.grad
        tensor([1.0000, 0.9000])
    """
    reward_sa, discounted = _bellman_operands(transition, reward, terminal, gamma, state_reward)
    return _PolicyIterationQ.apply(reward_sa, discounted, initial_policy, max_iters)


def boltzmann_log_likelihood(q: Tensor, states: Tensor, actions: Tensor, alpha: float = 1.0) -> Tensor:
    """Boltzmann demonstration log-likelihood (paper Eqs. 1-2).

    ``sum_n log softmax(alpha * Q(s_n, .))[a_n]``.

    Args:
        q: ``[..., S, A]`` Q-values.
        states: ``[N]`` int64 demonstrated states.
        actions: ``[N]`` int64 demonstrated actions.
        alpha: Boltzmann rationality coefficient.

    Returns:
        ``[...]`` total log-likelihood.

    Examples:
        >>> import math
        >>> import torch
        >>> from torchrl_qvirl.planning import boltzmann_log_likelihood
        >>> q = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]])      # p(a=1 | s=0) = 3/4, p(a | s=1) = 1/2
        >>> ll = boltzmann_log_likelihood(q, states=torch.tensor([0, 1]), actions=torch.tensor([1, 0]))
        >>> round(float(ll), 4) == round(math.log(0.75) + math.log(0.5), 4)
        True
    """
    if states.shape != actions.shape or states.ndim != 1:
        raise ValueError(
            f"states and actions must both be [N], got {tuple(states.shape)} and {tuple(actions.shape)}"
        )
    logits = alpha * q
    # Explicit logsumexp: torch.log_softmax on tiny contiguous CPU tensors can
    # hit a slow multi-threaded path (~ms per call), which dominates NUTS.
    log_pi = logits - torch.logsumexp(logits, dim=-1, keepdim=True)  # [..., S, A]
    return log_pi[..., states, actions].sum(-1)


def greedy_policy(q: Tensor) -> Tensor:
    """``[..., S]`` int64 greedy actions ``argmax_a Q(s, a)`` of ``q`` ``[..., S, A]``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.planning import greedy_policy
        >>> greedy_policy(torch.tensor([[0.81, 0.9], [1.0, 1.0]]))   # ties go to the first action
        tensor([1, 0])
    """
    return q.argmax(-1)
