"""The hazard gridworld's layout as a point mass in the unit square, with continuous actions.

The 7x7 grid of :mod:`torchrl_qvirl.envs.hazard_gridworld` laid over ``[0, 1]²``: cell ``(row, col)`` is the
square ``col / 7 ≤ x < (col + 1) / 7``, ``row / 7 ≤ y < (row + 1) / 7``, so **x runs along the columns (left to
right) and y along the rows (top to bottom)**, row 0 at y = 0 as in the gridworld's drawings. The goal is the square
of cell (3, 6), the hazard the 3x3 block of cells (2..4, 2..4)::

    y=0  E . . . . . .
         E . . . . . .
         T . H H H . .
         T . H H H . G
         T . H H H . .
         E . . . . . .
    y=1  E . . . . . .
        x=0         x=1

A step moves the point by ``step_size · action`` (``action = (dx, dy) ∈ [−1, 1]²``, clipped to the box; step_size
1/7 is one cell) plus Gaussian slip noise of std ``slip_std`` per coordinate (drawn from the env's seeded
generator), and clips the new position to the square. Reward: ``goal_reward`` when the step ends in the goal
square (the episode terminates there), else ``hazard_reward`` when the step started in the hazard square, else
``step_reward``. Each step's ``"hazard"`` entry says whether it started in the hazard. :func:`simulate_point_mass`
runs the same dynamics for a batch of episodes at once (evaluation); :func:`make_point_mass_hazard_env` adds
TorchRL's :class:`~torchrl.envs.StepCounter` for the episode cut.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_qvirl.envs.hazard_gridworld import (
    GOAL_REWARD,
    HAZARD_CELLS,
    HAZARD_GOAL,
    HAZARD_GRID_SIZE,
    HAZARD_REWARD,
    STEP_REWARD,
)

__all__ = ["PointMassHazardEnv", "make_point_mass_hazard_env", "simulate_point_mass", "cell_centre", "cell_of"]

#: Std of the per-coordinate Gaussian slip added to every step (a seventh of a cell).
SLIP_STD = 0.02
#: Episode cut of :func:`make_point_mass_hazard_env` (steps; the expert needs ~8-11).
MAX_STEPS = 50
_HAZARD_ROWS = (min(r for r, _ in HAZARD_CELLS), max(r for r, _ in HAZARD_CELLS))
_HAZARD_COLS = (min(c for _, c in HAZARD_CELLS), max(c for _, c in HAZARD_CELLS))


def cell_centre(row: int, col: int, grid_size: int = HAZARD_GRID_SIZE) -> Tensor:
    """``[2]`` position ``(x, y) = ((col + ½) / size, (row + ½) / size)`` of cell ``(row, col)``'s centre."""
    if not (0 <= row < grid_size and 0 <= col < grid_size):
        raise ValueError(f"cell ({row}, {col}) is outside the {grid_size}x{grid_size} grid")
    return torch.tensor([(col + 0.5) / grid_size, (row + 0.5) / grid_size])


def cell_of(position: Tensor, grid_size: int = HAZARD_GRID_SIZE) -> Tensor:
    """``[*B, 2]`` int64 ``(row, col)`` of the cells holding ``position [*B, 2]`` (``(x, y)``; x = 1 or y = 1 fall in
    the last column or row)."""
    index = (position * grid_size).floor().long().clamp(0, grid_size - 1)
    return index.flip(-1)


def _in_block(position: Tensor, rows: tuple[int, int], cols: tuple[int, int], grid_size: int) -> Tensor:
    cell = cell_of(position, grid_size)
    return (cell[..., 0] >= rows[0]) & (cell[..., 0] <= rows[1]) & (cell[..., 1] >= cols[0]) & (cell[..., 1] <= cols[1])


def in_hazard(position: Tensor, grid_size: int = HAZARD_GRID_SIZE) -> Tensor:
    """``[*B]`` bool: ``position [*B, 2]`` lies in the hazard block's square."""
    return _in_block(position, _HAZARD_ROWS, _HAZARD_COLS, grid_size)


def in_goal(position: Tensor, grid_size: int = HAZARD_GRID_SIZE) -> Tensor:
    """``[*B]`` bool: ``position [*B, 2]`` lies in the goal cell's square."""
    row, col = HAZARD_GOAL
    return _in_block(position, (row, row), (col, col), grid_size)


def default_start_cells(grid_size: int = HAZARD_GRID_SIZE) -> tuple[tuple[int, int], ...]:
    """Every cell that is neither the goal nor a hazard cell (the uniform reset's choices)."""
    blocked = set(HAZARD_CELLS) | {HAZARD_GOAL}
    return tuple((r, c) for r in range(grid_size) for c in range(grid_size) if (r, c) not in blocked)


def point_mass_step(position: Tensor, action: Tensor, noise: Tensor, *, step_size: float, goal_reward: float = GOAL_REWARD,
                    hazard_reward: float = HAZARD_REWARD, step_reward: float = STEP_REWARD) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One step of the dynamics for ``[*B, 2]`` positions, actions and standard-normal-times-std ``noise``:
    ``(next_position, reward [*B], terminated [*B], hazard [*B])``, with the module docstring's conventions."""
    next_position = (position + step_size * action.clamp(-1.0, 1.0) + noise).clamp(0.0, 1.0)
    hazard = in_hazard(position)
    terminated = in_goal(next_position)
    reward = torch.where(terminated, goal_reward, torch.where(hazard, hazard_reward, step_reward))
    return next_position, reward.to(position.dtype), terminated, hazard


def _check_cells(cells, grid_size: int) -> tuple[tuple[int, int], ...]:
    cells = tuple((int(r), int(c)) for r, c in cells)
    if not cells:
        raise ValueError("start_cells must name at least one (row, col) cell, or be None")
    for r, c in cells:
        if not (0 <= r < grid_size and 0 <= c < grid_size):
            raise ValueError(f"start cell ({r}, {c}) is outside the {grid_size}x{grid_size} grid")
        if (r, c) == HAZARD_GOAL:
            raise ValueError(f"start cell ({r}, {c}) is the goal")
    return cells


class PointMassHazardEnv(EnvBase):
    """A point mass in the unit square with the hazard gridworld's goal and hazard (see the module docstring).

    Specs (batch size ``()``, batch-locked):
        ``"observation"``: ``[2]`` float32 position ``(x, y) ∈ [0, 1]²`` (x along the columns, y along the rows).
        ``"hazard"``: ``[1]`` bool, the step that led here started in the hazard (False after a reset).
        ``"action"``: ``Bounded(−1, 1, shape=(2,))``, the move ``(dx, dy)`` in units of ``step_size``.
        ``"reward"``: ``[1]`` float32. ``"terminated"`` / ``"truncated"`` / ``"done"``: ``[1]`` bool;
        terminated on entering the goal square; never truncated here (:func:`make_point_mass_hazard_env` adds
        TorchRL's ``StepCounter``).

    Args:
        start_cells (sequence of (row, col), optional): each reset starts at the centre of one of these cells,
            drawn uniformly with the env's generator; default every cell that is neither the goal nor a hazard
            cell. A single cell gives a fixed start.
        step_size (float): the displacement of a unit action; default one cell (1/7).
        slip_std (float): std of the Gaussian slip per coordinate and step; default 0.02.
        goal_reward, hazard_reward, step_reward (float): the hazard gridworld's +1, −1, −0.05.
        seed (int, optional): seeds the generator of the slips and start draws (:meth:`set_seed`).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import PointMassHazardEnv
        >>> env = PointMassHazardEnv(start_cells=[(3, 4)], slip_std=0.0, seed=0)   # the hazard's east column
        >>> env.reset()["observation"]                                            # the cell's centre (x, y)
        tensor([0.6429, 0.5000])
        >>> td = env.step(env.reset().set("action", torch.tensor([1.0, 0.0])))       # one cell to the right
        >>> td["next", "observation"], td["next", "reward"], td["next", "hazard"]
        (tensor([0.7857, 0.5000]), tensor([-1.]), tensor([True]))
        >>> td = env.step(td["next"].clone().set("action", torch.tensor([1.0, 0.0])))  # into the goal (3, 6)
        >>> td["next", "reward"], td["next", "terminated"]
        (tensor([1.]), tensor([True]))
    """

    batch_locked = True

    def __init__(self, start_cells: Sequence[Sequence[int]] | None = None, *, step_size: float = 1.0 / HAZARD_GRID_SIZE,
                 slip_std: float = SLIP_STD, goal_reward: float = GOAL_REWARD, hazard_reward: float = HAZARD_REWARD,
                 step_reward: float = STEP_REWARD, seed: int | None = None, device: torch.device | str | None = None):
        if not step_size > 0:
            raise ValueError(f"step_size must be positive, got {step_size}")
        if not slip_std >= 0:
            raise ValueError(f"slip_std must be >= 0, got {slip_std}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.grid_size = HAZARD_GRID_SIZE
        self.start_cells = _check_cells(default_start_cells() if start_cells is None else start_cells, self.grid_size)
        self._starts = torch.stack([cell_centre(r, c) for r, c in self.start_cells])
        self.step_size, self.slip_std = float(step_size), float(slip_std)
        self.rewards = dict(goal_reward=float(goal_reward), hazard_reward=float(hazard_reward), step_reward=float(step_reward))
        flag = Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            observation=Bounded(low=0.0, high=1.0, shape=(2,), dtype=torch.float32, device=self.device),
            hazard=flag.clone(), shape=(), device=self.device)
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(2,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(), device=self.device)
        self._position = self._starts[0].clone()
        self._rng: torch.Generator | None = None
        self.set_seed(int(torch.empty((), dtype=torch.int64).random_().item()) if seed is None else seed)

    @property
    def position(self) -> Tensor:
        """``[2]`` the point's current ``(x, y)``."""
        return self._position.clone()

    def _flag(self, value) -> Tensor:
        return torch.as_tensor(value, dtype=torch.bool, device=self.device).reshape(1)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        index = int(torch.randint(len(self.start_cells), (), generator=self._rng)) if len(self.start_cells) > 1 else 0
        self._position = self._starts[index].clone()
        false = self._flag(False)
        return TensorDict(observation=self._position.to(self.device), hazard=false, done=false.clone(),
                          terminated=false.clone(), truncated=false.clone(), batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(2).detach().cpu().float()
        noise = torch.randn(2, generator=self._rng) * self.slip_std
        position, reward, terminated, hazard = point_mass_step(self._position, action, noise, step_size=self.step_size,
                                                               **self.rewards)
        self._position = position
        return TensorDict(observation=position.to(self.device), hazard=self._flag(hazard),
                          reward=reward.reshape(1).to(self.device), done=self._flag(terminated),
                          terminated=self._flag(terminated), truncated=self._flag(False),
                          batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        rng = torch.Generator()
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self._rng = rng


def make_point_mass_hazard_env(start_cells: Sequence[Sequence[int]] | None = None, *, max_steps: int = MAX_STEPS,
                               seed: int | None = None, **kwargs) -> TransformedEnv:
    """:class:`PointMassHazardEnv` (``start_cells``, ``seed`` and ``kwargs`` passed on) cut after ``max_steps``
    steps by TorchRL's :class:`~torchrl.envs.StepCounter` (``"truncated"``, with a ``"step_count"`` entry).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_qvirl.envs import make_point_mass_hazard_env
        >>> env = make_point_mass_hazard_env([(3, 0)], max_steps=5, seed=0)
        >>> check_env_specs(env)
        >>> rollout = env.rollout(100)                     # random actions never reach the goal in 5 steps
        >>> rollout.shape, bool(rollout["next", "truncated"][-1])
        (torch.Size([5]), True)
    """
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    return TransformedEnv(PointMassHazardEnv(start_cells, seed=seed, **kwargs), StepCounter(max_steps=int(max_steps)))


@torch.no_grad()
def simulate_point_mass(policy, starts: Tensor, *, max_steps: int = MAX_STEPS, generator: torch.Generator | None = None,
                        step_size: float = 1.0 / HAZARD_GRID_SIZE, slip_std: float = SLIP_STD,
                        goal_reward: float = GOAL_REWARD, hazard_reward: float = HAZARD_REWARD,
                        step_reward: float = STEP_REWARD) -> dict:
    """``E`` episodes at once from ``starts [E, 2]`` with :class:`PointMassHazardEnv`'s dynamics (the same
    :func:`point_mass_step`), ``policy`` a TensorDict module mapping ``observation [E, 2]`` to ``action [E, 2]``.
    An episode ends on entering the goal or after ``max_steps`` steps. Returns ``[E]`` tensors ``return``,
    ``hazard_visit`` (bool: the point was ever inside the hazard square, the start included), ``reached_goal``,
    ``length``, and ``positions [max_steps + 1, E, 2]`` (frozen once an episode ends).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_qvirl.envs import simulate_point_mass
        >>> right = TensorDictModule(lambda o: torch.tensor([1.0, 0.0]).expand_as(o), ["observation"], ["action"])
        >>> out = simulate_point_mass(right, torch.tensor([[0.5 / 7, 3.5 / 7]]), slip_std=0.0)  # (3, 0) -> the goal
        >>> out["length"].tolist(), round(out["return"].item(), 4), out["hazard_visit"].tolist()
        ([6], -2.1, [True])
    """
    position = starts.float().clone()
    num = position.shape[0]
    alive = torch.ones(num, dtype=torch.bool)
    ret = torch.zeros(num)
    length = torch.zeros(num, dtype=torch.int64)
    visited = in_hazard(position)
    reached = torch.zeros(num, dtype=torch.bool)
    positions = [position.clone()]
    for _ in range(max_steps):
        if not alive.any():
            positions.append(position.clone())
            continue
        action = policy(TensorDict(observation=position.clone(), batch_size=[num])).get("action").float()
        noise = torch.randn(num, 2, generator=generator) * slip_std
        nxt, reward, terminated, _ = point_mass_step(position, action, noise, step_size=step_size, goal_reward=goal_reward,
                                                     hazard_reward=hazard_reward, step_reward=step_reward)
        ret += torch.where(alive, reward, 0.0)
        length += alive.long()
        position = torch.where(alive[:, None], nxt, position)
        visited |= alive & in_hazard(position)
        reached |= alive & terminated
        alive &= ~terminated
        positions.append(position.clone())
    return {"return": ret, "hazard_visit": visited, "reached_goal": reached, "length": length,
            "positions": torch.stack(positions)}
