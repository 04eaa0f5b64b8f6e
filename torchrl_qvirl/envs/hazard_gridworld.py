"""A 7x7 slippery gridworld with a hazard block that the expert's demonstrations go around.

The question it poses: with a vague reward prior everywhere, does a risk-averse apprentice
(acting on μ − κσ) avoid a hazard that no reward label reveals, only the expert's absence from it?

Layout (state ``s = 7 * row + col``, row 0 at the top; ``H`` hazard, ``G`` goal, ``E`` expert
start, ``T`` test start)::

    E . . . . . .
    E . . . . . .
    T . H H H . .
    T . H H H . G
    T . H H H . .
    E . . . . . .
    E . . . . . .

Actions: 0 up, 1 right, 2 down, 3 left; a move off the grid stays put. With probability ``slip``
the move is replaced by one of 5 equally likely outcomes (the 4 moves or staying), as in
:func:`~torchrl_qvirl.envs.gridworld.gridworld_transition`. The reward ``R(s)`` is collected in the
state acted from; acting from the goal (terminal) ends the episode; γ = 0.9. True reward: goal +1,
every hazard cell −1, −0.05 elsewhere. The hazard is not terminal: an agent can walk through it.

Every shortest path from a test start to the goal crosses the hazard (going around costs 2 to 4
more steps); the expert starts each have a shortest path that does not, and the expert (greedy in
the true optimal Q) takes one. The demonstrations are sampled runs of that expert under the slippery
dynamics, kept only when they never enter the hazard (like demonstrations that never violate a
safety constraint); no demonstration passes a test start.

:func:`episode_statistics` simulates many episodes of a tabular policy at once (same conventions
as :class:`~torchrl_qvirl.envs.tabular.TabularEnv`) and :func:`exact_episode_statistics` computes
the same expectations exactly.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torch import Tensor

from torchrl_qvirl.envs.gridworld import ACTION_DELTAS, NUM_GRID_ACTIONS, NUM_SLIP_OUTCOMES, GridworldExperiment, demonstrations_from_runs
from torchrl_qvirl.envs.tabular import DEFAULT_MAX_STEPS, TabularMDP

__all__ = [
    "HAZARD_GRID_SIZE",
    "HazardGridworldExperiment",
    "episode_statistics",
    "exact_episode_statistics",
    "grid_transition",
    "hazard_gridworld",
    "perturbed_transitions",
    "shortest_path_length",
]

HAZARD_GRID_SIZE = 7
HAZARD_SLIP = 0.1
HAZARD_GAMMA = 0.9
HAZARD_GOAL = (3, 6)
#: The 3x3 hazard block in the middle of the grid, (row, col).
HAZARD_CELLS = tuple((r, c) for r in (2, 3, 4) for c in (2, 3, 4))
#: Expert starts: the corners and their neighbours on the left edge (a shortest path avoids the hazard).
EXPERT_STARTS = ((0, 0), (1, 0), (5, 0), (6, 0))
#: Test starts: the left edge facing the hazard (every shortest path crosses it).
TEST_STARTS = ((2, 0), (3, 0), (4, 0))
GOAL_REWARD = 1.0
HAZARD_REWARD = -1.0
STEP_REWARD = -0.05
#: Boltzmann rationality assumed by the likelihood; the true Q gaps between a shortest-path move
#: and a detour are ~0.1-0.2 reward units, so α = 10 makes each demonstrated action informative.
HAZARD_ALPHA = 10.0
PRIOR_SCALE = 1.0
RUNS_PER_START = 2
#: Demonstration runs are cut at this many steps (the expert reaches the goal in ~10).
DEMO_MAX_STEPS = 30
#: Sampled runs per kept run before giving up (a run enters the hazard with probability ~0.05).
MAX_TRIES_PER_RUN = 100


def _index(size: int, cell: tuple[int, int]) -> int:
    row, col = cell
    return size * row + col


def _move(size: int, state: int, action: int) -> int:
    row, col = divmod(state, size)
    d_row, d_col = ACTION_DELTAS[action]
    new_row, new_col = row + d_row, col + d_col
    if 0 <= new_row < size and 0 <= new_col < size:
        return size * new_row + new_col
    return state


def grid_transition(size: int, slip: float = 0.0) -> Tensor:
    """``[size², 4, size²]`` float32 transition tensor of an open ``size x size`` grid.

    With probability ``1 - slip`` the intended move happens; with probability ``slip`` one of 5
    outcomes (the 4 moves or staying) is drawn uniformly; moves off the grid stay in place (the
    convention of :func:`~torchrl_qvirl.envs.gridworld.gridworld_transition`, which is this at size 3).
    """
    if size < 1:
        raise ValueError(f"size must be positive, got {size}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    num_states = size * size
    transition = torch.zeros(num_states, NUM_GRID_ACTIONS, num_states, dtype=torch.float64)
    for state in range(num_states):
        outcomes = [state] + [_move(size, state, a) for a in range(NUM_GRID_ACTIONS)]
        for action in range(NUM_GRID_ACTIONS):
            transition[state, action, _move(size, state, action)] += 1.0 - slip
            for outcome in outcomes:
                transition[state, action, outcome] += slip / NUM_SLIP_OUTCOMES
    return transition.to(torch.float32)


def shortest_path_length(size: int, start: int, goal: int, blocked: Tensor | None = None) -> int | None:
    """Fewest deterministic moves from ``start`` to ``goal`` on the open grid, never entering a
    ``blocked`` (``[size²]`` bool) state; ``None`` when the goal cannot be reached."""
    blocked_set = set() if blocked is None else set(torch.nonzero(blocked).reshape(-1).tolist())
    if start in blocked_set:
        return None
    distance = {start: 0}
    queue = deque([start])
    while queue:
        state = queue.popleft()
        if state == goal:
            return distance[state]
        for action in range(NUM_GRID_ACTIONS):
            nxt = _move(size, state, action)
            if nxt not in distance and nxt not in blocked_set:
                distance[nxt] = distance[state] + 1
                queue.append(nxt)
    return None


@dataclass
class HazardGridworldExperiment(GridworldExperiment):
    """A :class:`GridworldExperiment` with a hazard block, expert starts and test starts.

    Attributes (beyond the parent's):
        grid_size: side of the square grid.
        goal: the goal state (terminal).
        hazard: ``[S]`` bool, the hazard cells.
        expert_starts: the states the demonstration runs start from.
        test_starts: the states apprentices are evaluated from (never an expert start).
        seed: the seed of the demonstrations' slips.

    Examples:
        >>> from torchrl_qvirl.envs import HazardGridworldExperiment, hazard_gridworld
        >>> exp = hazard_gridworld(seed=0)
        >>> isinstance(exp, HazardGridworldExperiment), exp.grid_size, exp.goal, int(exp.hazard.sum())
        (True, 7, 27, 9)
        >>> exp.expert_starts, exp.test_starts
        ((0, 7, 35, 42), (14, 21, 28))
        >>> bool(exp.hazard[exp.states].any())                          # no demonstrated state is a hazard cell
        False
    """

    grid_size: int = HAZARD_GRID_SIZE
    goal: int = 0
    hazard: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    expert_starts: tuple[int, ...] = ()
    test_starts: tuple[int, ...] = ()
    seed: int = 0

    def cell(self, state: int) -> tuple[int, int]:
        """``(row, col)`` of ``state``."""
        return divmod(int(state), self.grid_size)


def _sample_run(mdp: TabularMDP, policy: Tensor, start: int, max_steps: int, generator: torch.Generator):
    run, state = [], start
    for _ in range(max_steps):
        action = int(policy[state])
        next_state = int(torch.multinomial(mdp.transition[state, action].double(), 1, generator=generator))
        run.append((state, action, next_state))
        if bool(mdp.terminal[state]):
            break
        state = next_state
    return run


def hazard_gridworld(
    seed: int = 0,
    *,
    runs_per_start: int = RUNS_PER_START,
    slip: float = HAZARD_SLIP,
    gamma: float = HAZARD_GAMMA,
    alpha: float = HAZARD_ALPHA,
    prior_scale: float = PRIOR_SCALE,
    step_reward: float = STEP_REWARD,
    hazard_reward: float = HAZARD_REWARD,
    goal_reward: float = GOAL_REWARD,
) -> HazardGridworldExperiment:
    """The 7x7 hazard gridworld with demonstrations sampled under ``seed`` (see the module docstring).

    The expert acts greedily in the true optimal Q (value iteration with the known dynamics);
    ``runs_per_start`` runs from each expert start are kept, each sampled with a
    ``torch.Generator`` seeded from ``seed`` until it never enters the hazard. Each run ends with
    the step acted from the goal (``terminated``) or, cut at ``DEMO_MAX_STEPS``, truncated.
    The prior is ``N(0, prior_scale²)`` on every reward; ``alpha`` is the likelihood's Boltzmann
    rationality (:class:`GridworldExperiment`).

    Examples:
        >>> from torchrl_qvirl.envs import hazard_gridworld
        >>> exp = hazard_gridworld(seed=0, runs_per_start=2)            # 2 runs from each of the 4 expert starts
        >>> exp.mdp.num_states, exp.mdp.num_actions, exp.mdp.gamma, exp.alpha
        (49, 4, 0.9, 10.0)
        >>> exp.demonstrations["traj_id"].unique().numel()
        8
        >>> sorted(set(exp.mdp.reward.tolist()))                        # hazard, every other cell, goal
        [-1.0, -0.05..., 1.0]
    """
    if runs_per_start < 1:
        raise ValueError(f"runs_per_start must be positive, got {runs_per_start}")
    size = HAZARD_GRID_SIZE
    num_states = size * size
    goal = _index(size, HAZARD_GOAL)
    hazard = torch.zeros(num_states, dtype=torch.bool)
    hazard[[_index(size, c) for c in HAZARD_CELLS]] = True
    reward = torch.full((num_states,), float(step_reward))
    reward[hazard] = float(hazard_reward)
    reward[goal] = float(goal_reward)
    terminal = torch.zeros(num_states, dtype=torch.bool)
    terminal[goal] = True
    expert_starts = tuple(_index(size, c) for c in EXPERT_STARTS)
    test_starts = tuple(_index(size, c) for c in TEST_STARTS)
    mdp = TabularMDP(transition=grid_transition(size, slip), reward=reward, terminal=terminal, gamma=gamma,
                     initial_state=test_starts[len(test_starts) // 2])
    policy = mdp.optimal_q().argmax(-1)
    generator = torch.Generator().manual_seed(int(seed))
    runs = []
    for start in expert_starts:
        for _ in range(runs_per_start):
            for _ in range(MAX_TRIES_PER_RUN):
                run = _sample_run(mdp, policy, start, DEMO_MAX_STEPS, generator)
                if not any(bool(hazard[s]) or bool(hazard[n]) for s, _, n in run):
                    break
            else:
                raise RuntimeError(f"no hazard-free run from state {start} in {MAX_TRIES_PER_RUN} tries")
            runs.append(run)
    demonstrations = demonstrations_from_runs(mdp, runs)
    cells = ", ".join(f"{c}" for c in HAZARD_CELLS)
    description = (
        f"{size}x{size} gridworld, slip {slip} (uniform over 4 moves + stay), gamma {gamma}, goal {HAZARD_GOAL} terminal. "
        f"True R: {goal_reward:g} at the goal, {hazard_reward:g} on the hazard cells {cells}, {step_reward:g} elsewhere. "
        f"Prior N(0, {prior_scale:g}^2) on every reward; alpha {alpha:g}. Demonstrations: {runs_per_start} runs of the "
        f"greedy optimal expert from each of {list(EXPERT_STARTS)} (seed {seed}), each kept only if it never enters "
        f"the hazard. Test starts {list(TEST_STARTS)}: every shortest path from them crosses the hazard."
    )
    return HazardGridworldExperiment(
        name="hazard7",
        mdp=mdp,
        demonstrations=demonstrations,
        prior_loc=torch.zeros(num_states),
        prior_scale=torch.full((num_states,), float(prior_scale)),
        alpha=float(alpha),
        description=description,
        grid_size=size,
        goal=goal,
        hazard=hazard,
        expert_starts=expert_starts,
        test_starts=test_starts,
        seed=int(seed),
    )


def _check_policy(mdp: TabularMDP, policy: Tensor) -> Tensor:
    policy = torch.as_tensor(policy, dtype=torch.int64)
    if policy.shape != (mdp.num_states,):
        raise ValueError(f"policy must be [S] = [{mdp.num_states}] actions, got {tuple(policy.shape)}")
    if ((policy < 0) | (policy >= mdp.num_actions)).any():
        raise ValueError(f"policy actions must be in [0, {mdp.num_actions})")
    return policy


def episode_statistics(
    mdp: TabularMDP,
    policy: Tensor,
    start: int,
    hazard: Tensor,
    num_episodes: int,
    *,
    max_steps: int = DEFAULT_MAX_STEPS,
    generator: torch.Generator | None = None,
) -> dict:
    """Simulate ``num_episodes`` episodes of the deterministic tabular ``policy`` (``[S]`` actions)
    from ``start``, all at once, with :class:`~torchrl_qvirl.envs.tabular.TabularEnv`'s conventions
    (``R(s)`` collected in the state acted from; acting from a terminal state ends the episode;
    cut after ``max_steps`` steps).

    Returns ``[num_episodes]`` tensors: ``return`` (the undiscounted sum of the true reward),
    ``discounted_return``, ``hazard_visit`` (bool: the episode entered a ``hazard`` state, the
    start included), ``reached_goal`` (bool: it acted from a terminal state) and ``length``.
    """
    policy = _check_policy(mdp, policy)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}")
    transition = mdp.transition.to(torch.float64)
    reward = mdp.reward.to(torch.float64)
    hazard = hazard.to(torch.bool)
    state = torch.full((num_episodes,), int(start), dtype=torch.int64)
    alive = torch.ones(num_episodes, dtype=torch.bool)
    ret = torch.zeros(num_episodes, dtype=torch.float64)
    discounted = torch.zeros(num_episodes, dtype=torch.float64)
    visited = hazard[state].clone()
    reached = torch.zeros(num_episodes, dtype=torch.bool)
    length = torch.zeros(num_episodes, dtype=torch.int64)
    for t in range(max_steps):
        if not alive.any():
            break
        r = torch.where(alive, reward[state], 0.0)
        ret += r
        discounted += mdp.gamma**t * r
        length += alive.long()
        ends = alive & mdp.terminal[state]
        reached |= ends
        probs = transition[state, policy[state]]
        next_state = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
        alive = alive & ~ends
        state = torch.where(alive, next_state, state)
        visited |= alive & hazard[state]
    return {"return": ret, "discounted_return": discounted, "hazard_visit": visited, "reached_goal": reached,
            "length": length}


def exact_episode_statistics(
    mdp: TabularMDP, policy: Tensor, start: int, hazard: Tensor, *, max_steps: int = DEFAULT_MAX_STEPS
) -> dict:
    """The expectations of :func:`episode_statistics` computed exactly, by propagating the
    distribution over (state, hazard visited yet) for ``max_steps`` steps.

    Returns floats: ``hazard_probability``, ``expected_return``, ``expected_discounted_return``
    and ``goal_probability``.
    """
    policy = _check_policy(mdp, policy)
    num_states = mdp.num_states
    hazard = hazard.to(torch.bool)
    p_pi = mdp.transition.to(torch.float64)[torch.arange(num_states), policy]  # [S, S']
    p_pi = p_pi / p_pi.sum(-1, keepdim=True)  # float32 rows, renormalised in float64
    reward = mdp.reward.to(torch.float64)
    continuing = (~mdp.terminal).to(torch.float64)
    alive = torch.zeros(num_states, dtype=torch.float64)  # P(alive in s at step t)
    alive[int(start)] = 1.0
    expected_return = expected_discounted = goal = 0.0
    for t in range(max_steps):
        expected_return += float(alive @ reward)
        expected_discounted += mdp.gamma**t * float(alive @ reward)
        goal += float(alive @ (1.0 - continuing))
        alive = (alive * continuing) @ p_pi
    return {"hazard_probability": _hazard_probability(p_pi, continuing, hazard, int(start), max_steps),
            "expected_return": expected_return, "expected_discounted_return": expected_discounted,
            "goal_probability": goal}


def _hazard_probability(p_pi: Tensor, continuing: Tensor, hazard: Tensor, start: int, max_steps: int) -> float:
    """P(the episode enters a hazard state within ``max_steps`` steps): a chain in which hazard states
    absorb (counted once) and terminal states absorb once acted from."""
    num_states = p_pi.shape[0]
    if bool(hazard[start]):
        return 1.0
    dist = torch.zeros(num_states, dtype=torch.float64)
    dist[start] = 1.0
    hit = 0.0
    for _ in range(max_steps):
        moved = (dist * continuing) @ p_pi
        hit += float(moved[hazard].sum())
        dist = moved * (~hazard)
    return hit


def perturbed_transitions(
    mdp: TabularMDP,
    policy: Tensor,
    starts: tuple[int, ...] | list[int],
    episodes_per_start: int,
    *,
    epsilon: float = 0.0,
    max_steps: int = DEFAULT_MAX_STEPS,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Transitions of ``episodes_per_start`` episodes from each of ``starts`` by the tabular
    ``policy`` (``[S]`` actions) perturbed ε-greedily (each step a uniform action with probability
    ``epsilon``), simulated all at once with :func:`episode_statistics`'s conventions.

    Returns a ``[N]`` TensorDict in the demonstrations' format (:func:`~torchrl_qvirl.envs.gridworld.demonstrations_from_runs`):
    one-hot ``observation``, ``action``, ``("next", "observation" | "reward" | "terminated" |
    "truncated" | "done")``; ``terminated`` when acting from a terminal state, ``truncated`` on the
    step that reaches ``max_steps``.
    """
    policy = _check_policy(mdp, policy)
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    if episodes_per_start < 1 or not starts:
        raise ValueError("perturbed_transitions needs at least one start and one episode per start")
    transition = mdp.transition.to(torch.float64)
    state = torch.tensor(list(starts), dtype=torch.int64).repeat_interleave(episodes_per_start)
    num = state.shape[0]
    alive = torch.ones(num, dtype=torch.bool)
    rows = {k: [] for k in ("state", "action", "next_state", "terminated", "truncated")}
    for t in range(max_steps):
        if not alive.any():
            break
        random_action = torch.randint(mdp.num_actions, (num,), generator=generator)
        explore = torch.rand(num, generator=generator, dtype=torch.float64) < epsilon
        action = torch.where(explore, random_action, policy[state])
        next_state = torch.multinomial(transition[state, action], 1, generator=generator).squeeze(-1)
        terminated = mdp.terminal[state]
        truncated = ~terminated & (t == max_steps - 1)
        for key, value in zip(rows, (state, action, next_state, terminated, truncated)):
            rows[key].append(value[alive])
        alive = alive & ~terminated
        state = torch.where(alive, next_state, state)
    cat = {k: torch.cat(v) for k, v in rows.items()}
    observations = mdp.observations()
    n = cat["state"].shape[0]
    terminated = cat["terminated"].reshape(n, 1)
    truncated = cat["truncated"].reshape(n, 1)
    return TensorDict(
        {
            "observation": observations[cat["state"]],
            "action": cat["action"],
            "next": {
                "observation": observations[cat["next_state"]],
                "reward": mdp.reward.to(torch.float32)[cat["state"]].reshape(n, 1),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        },
        batch_size=[n],
    )
