"""A finite (tabular) MDP and the TorchRL environment that simulates it (one-hot observations).
Planning on it (value/policy iteration) is in :mod:`torchrl_qvirl.planning.tabular`."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_qvirl.planning.tabular import value_iteration

__all__ = ["TabularMDP", "TabularEnv", "DEFAULT_MAX_STEPS"]

#: Absolute tolerance used to check that transition rows sum to one.
ROW_SUM_ATOL = 1e-5
#: Episode cut of :class:`TabularEnv` (steps).
DEFAULT_MAX_STEPS = 50


@dataclass
class TabularMDP:
    """A finite MDP with a state-only reward.

    Attributes:
        transition: ``[S, A, S']`` float, ``transition[s, a, s'] = P(s'|s, a)``;
            every row ``transition[s, a]`` sums to one.
        reward: ``[S]`` float, the true state-only reward ``R(s)``.
        terminal: ``[S]`` bool, whether acting from ``s`` ends the episode.
        gamma: discount factor in ``[0, 1)``.
        initial_state: index of the start state.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import TabularMDP
        >>> transition = torch.zeros(2, 2, 2)        # state 0: action 0 stays, action 1 moves to the goal 1
        >>> transition[0, 0, 0] = transition[0, 1, 1] = transition[1, :, 1] = 1.0
        >>> mdp = TabularMDP(transition, reward=torch.tensor([0.0, 1.0]), terminal=torch.tensor([False, True]), gamma=0.9)
        >>> mdp.num_states, mdp.num_actions
        (2, 2)
        >>> mdp.observations()                       # one-hot observations [S, S]
        tensor([[1., 0.],
                [0., 1.]])
    """

    transition: Tensor
    reward: Tensor
    terminal: Tensor
    gamma: float
    initial_state: int = 0

    def __post_init__(self) -> None:
        transition = torch.as_tensor(self.transition)
        if transition.ndim != 3 or transition.shape[0] != transition.shape[2]:
            raise ValueError(
                f"TabularMDP.transition must have shape [S, A, S], got {tuple(transition.shape)}"
            )
        if not transition.is_floating_point():
            raise ValueError(f"TabularMDP.transition must be floating point, got {transition.dtype}")
        if (transition < 0).any():
            raise ValueError("TabularMDP.transition has negative probabilities")
        row_sums = transition.sum(-1)
        if not torch.allclose(row_sums, torch.ones_like(row_sums), atol=ROW_SUM_ATOL):
            worst = (row_sums - 1).abs().max().item()
            raise ValueError(
                f"TabularMDP.transition rows must sum to 1 (max deviation {worst:.3g})"
            )
        num_states = transition.shape[0]
        reward = torch.as_tensor(self.reward)
        if reward.shape != (num_states,) or not reward.is_floating_point():
            raise ValueError(
                f"TabularMDP.reward must be a float tensor of shape [{num_states}], "
                f"got {tuple(reward.shape)} {reward.dtype}"
            )
        terminal = torch.as_tensor(self.terminal)
        if terminal.shape != (num_states,) or terminal.dtype != torch.bool:
            raise ValueError(
                f"TabularMDP.terminal must be a bool tensor of shape [{num_states}], "
                f"got {tuple(terminal.shape)} {terminal.dtype}"
            )
        if not 0.0 <= float(self.gamma) < 1.0:
            raise ValueError(f"TabularMDP.gamma must be in [0, 1), got {self.gamma}")
        if not 0 <= int(self.initial_state) < num_states:
            raise ValueError(
                f"TabularMDP.initial_state must be in [0, {num_states}), got {self.initial_state}"
            )
        self.transition, self.reward, self.terminal = transition, reward, terminal
        self.gamma, self.initial_state = float(self.gamma), int(self.initial_state)

    @property
    def num_states(self) -> int:
        return self.transition.shape[0]

    @property
    def num_actions(self) -> int:
        return self.transition.shape[1]

    def observations(self) -> Tensor:
        """``[S, S]`` float32 one-hot encoding of every state (the env's observation)."""
        return torch.eye(self.num_states, dtype=torch.float32)

    def optimal_q(self) -> Tensor:
        """``[S, A]`` optimal Q-values under the true reward."""
        return value_iteration(self.transition, self.reward, self.terminal, self.gamma)


class TabularEnv(EnvBase):
    """TorchRL environment simulating a :class:`TabularMDP` with one-hot observations.

    Specs (batch size ``()``):
        ``"observation"``: ``[S]`` float32 one-hot of the current state.
        ``"action"``: ``Categorical(A)``, int64, shape ``()``.
        ``"reward"``: ``[1]`` float32, ``R(s)`` of the state acted from.
        ``"terminated"`` / ``"truncated"`` / ``"done"``: ``[1]`` bool;
        terminated when acting from a terminal state (its reward is collected
        once), truncated after ``max_steps`` steps (``None``: never).

    ``reset(TensorDict({"observation": one_hot}), set_state=True)`` starts
    from the given state instead of ``mdp.initial_state``. Next states are
    drawn with a ``torch.Generator`` seeded by :meth:`set_seed`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.envs import TabularEnv, gridworld_d1
        >>> env = TabularEnv(gridworld_d1().mdp, seed=0)           # deterministic 3x3 gridworld, start state 4
        >>> env.reset()["observation"].argmax().item()
        4
        >>> def up_then_right(td):                                 # actions: 0 up, 1 right, 2 down, 3 left
        ...     td["action"] = torch.tensor(0 if td["observation"].argmax() == 4 else 1)
        ...     return td
        >>> rollout = env.rollout(5, up_then_right)                # 4 -up-> 1 -right-> 2 (the goal, terminal)
        >>> rollout["next", "observation"].argmax(-1).tolist(), rollout["next", "reward"].squeeze(-1).tolist()
        ([1, 2, 2], [-1.0, -3.0, 30.0])
    """

    _supports_set_state = True

    def __init__(
        self,
        mdp: TabularMDP,
        max_steps: int | None = DEFAULT_MAX_STEPS,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.mdp = mdp
        self.max_steps = max_steps
        num_states, num_actions = mdp.num_states, mdp.num_actions
        self._transition = mdp.transition.to(torch.float64).cpu()
        self._reward = mdp.reward.to(torch.float32)
        self._terminal = mdp.terminal.to(torch.bool)
        self._observations = mdp.observations()
        self.observation_spec = Composite(
            observation=Bounded(low=0.0, high=1.0, shape=(num_states,), dtype=torch.float32, device=self.device),
            shape=(),
            device=self.device,
        )
        self.action_spec = Categorical(n=num_actions, shape=(), dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        done_leaf = Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=done_leaf, terminated=done_leaf.clone(), truncated=done_leaf.clone(), shape=(), device=self.device
        )
        self._state = mdp.initial_state
        self._elapsed_steps = 0
        self._rng: torch.Generator | None = None
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    @property
    def current_state(self) -> int:
        """Index of the state the agent is in."""
        return self._state

    def _observation(self, state: int) -> Tensor:
        return self._observations[state].to(self.device)

    def _flag(self, value: bool) -> Tensor:
        return torch.tensor([value], dtype=torch.bool, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        state = self.mdp.initial_state
        if kwargs.get("set_state") and tensordict is not None and "observation" in tensordict.keys():
            obs = tensordict.get("observation").reshape(-1).cpu()
            one_hot = torch.zeros_like(obs)
            one_hot[obs.argmax()] = 1.0
            if obs.shape != (self.mdp.num_states,) or not torch.equal(obs, one_hot):
                raise ValueError(
                    f"reset(set_state=True) needs a one-hot 'observation' of shape [{self.mdp.num_states}], got {obs}"
                )
            state = int(obs.argmax())
        self._state = state
        self._elapsed_steps = 0
        return TensorDict(
            {
                "observation": self._observation(state),
                "done": self._flag(False),
                "terminated": self._flag(False),
                "truncated": self._flag(False),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = int(tensordict.get("action").reshape(()))
        if not 0 <= action < self.mdp.num_actions:
            raise ValueError(f"action must be in [0, {self.mdp.num_actions}), got {action}")
        state = self._state
        reward = self._reward[state].reshape(1)
        terminated = bool(self._terminal[state])
        next_state = int(torch.multinomial(self._transition[state, action], 1, generator=self._rng))
        self._state = next_state
        self._elapsed_steps += 1
        truncated = (
            not terminated and self.max_steps is not None and self._elapsed_steps >= self.max_steps
        )
        return TensorDict(
            {
                "observation": self._observation(next_state),
                "reward": reward.to(self.device),
                "done": self._flag(terminated or truncated),
                "terminated": self._flag(terminated),
                "truncated": self._flag(truncated),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        rng = torch.Generator()
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self._rng = rng
