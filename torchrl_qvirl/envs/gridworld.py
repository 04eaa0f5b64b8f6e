"""The 3x3 gridworlds of the paper's appendix D.1 / D.2: transitions, rewards, priors and demonstrations
(simulated by :class:`~torchrl_qvirl.envs.tabular.TabularEnv`).

Layout (fixed): state ``s = 3 * row + col`` with row 0 at the top::

    0 1 2
    3 4 5
    6 7 8

Actions: 0 up, 1 right, 2 down, 3 left; a move off the grid stays in place.
The reward ``R(s)`` is collected in the state acted from, and acting from a
terminal state ends the episode, so ``Q(terminal, a) = R(terminal)`` as in
:func:`torchrl_qvirl.planning.value_iteration`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor

from torchrl_qvirl.envs.tabular import DEFAULT_MAX_STEPS, TabularEnv, TabularMDP  # noqa: F401 -- re-used by the experiments

__all__ = [
    "GRID_SIZE",
    "NUM_GRID_STATES",
    "NUM_GRID_ACTIONS",
    "UP",
    "RIGHT",
    "DOWN",
    "LEFT",
    "GridworldExperiment",
    "gridworld_transition",
    "gridworld_d1",
    "gridworld_d2",
    "gridworld_experiment",
    "demonstrations_from_runs",
]

GRID_SIZE = 3
NUM_GRID_STATES = GRID_SIZE * GRID_SIZE
UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
NUM_GRID_ACTIONS = 4
#: (d_row, d_col) of each action.
ACTION_DELTAS = ((-1, 0), (0, 1), (1, 0), (0, -1))
#: Number of equally likely outcomes of a slip: the 4 moves or staying put.
NUM_SLIP_OUTCOMES = 5

GOAL_STATE = 2  # top right, terminal in both experiments
D2_SLIP = 0.1
D2_GAMMA = 0.8
D2_GOAL_REWARD = 100.0
D2_OBSTACLE_STATE = 1
D2_OBSTACLE_REWARD = -30.0
D2_PRIOR_SCALE = 66.0

D1_GAMMA = 0.8
D1_UNKNOWN_STATE = 5
D1_GOAL_REWARD = 30.0
D1_STEP_REWARD = -1.0
D1_HAZARD_STATE = 1
D1_HAZARD_REWARD = -3.0
D1_UNKNOWN_TRUE_REWARD = -12.0
D1_KNOWN_PRIOR_SCALE = 0.1
D1_UNKNOWN_PRIOR_LOC = -1.0
D1_UNKNOWN_PRIOR_SCALE = 10.0
D1_START_STATE = 4
D1_DECISION_STATE = 8  # bottom right: cut through 5 (up) or go around (left)?


def _move(state: int, action: int) -> int:
    row, col = divmod(state, GRID_SIZE)
    d_row, d_col = ACTION_DELTAS[action]
    new_row, new_col = row + d_row, col + d_col
    if 0 <= new_row < GRID_SIZE and 0 <= new_col < GRID_SIZE:
        return GRID_SIZE * new_row + new_col
    return state


def gridworld_transition(slip: float = 0.0) -> Tensor:
    """``[9, 4, 9]`` float32 transition tensor of the 3x3 grid.

    With probability ``1 - slip`` the intended move happens; with probability
    ``slip`` one of 5 outcomes (the 4 moves or staying) is drawn uniformly, so
    the intended move has total probability ``1 - slip + slip / 5``. Moves off
    the grid stay in place. Terminal rows are ordinary rows here; the
    terminal mask lives in :class:`TabularMDP`.

    Examples:
        >>> from torchrl_qvirl.envs import gridworld_transition
        >>> p = gridworld_transition(slip=0.1)       # [S, A, S'] with actions up, right, down, left
        >>> p.shape
        torch.Size([9, 4, 9])
        >>> round(p[4, 0, 1].item(), 4), round(p[4, 0, 4].item(), 4)   # up from the centre; a slip may stay
        (0.92, 0.02)
        >>> bool(p.sum(-1).sub(1).abs().max() < 1e-6)
        True
    """
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    transition = torch.zeros(NUM_GRID_STATES, NUM_GRID_ACTIONS, NUM_GRID_STATES, dtype=torch.float64)
    for state in range(NUM_GRID_STATES):
        stay_and_moves = [state] + [_move(state, a) for a in range(NUM_GRID_ACTIONS)]
        for action in range(NUM_GRID_ACTIONS):
            transition[state, action, _move(state, action)] += 1.0 - slip
            for outcome in stay_and_moves:
                transition[state, action, outcome] += slip / NUM_SLIP_OUTCOMES
    return transition.to(torch.float32)


def demonstrations_from_runs(
    mdp: TabularMDP, runs: list[list[tuple[int, int, int]]]
) -> TensorDict:
    """Pack demonstration runs into a TorchRL transition TensorDict.

    Args:
        mdp: the MDP (for the true reward, terminal flags and encoding).
        runs: one list of ``(state, action, next_state)`` per run.

    Returns:
        ``[N]`` TensorDict with ``observation`` ``[N, S]``, ``action`` ``[N]``,
        ``("next", "observation")``, ``("next", "reward")`` ``[N, 1]`` (``R(s)``),
        ``("next", "terminated" | "truncated" | "done")`` ``[N, 1]``, ``traj_id``
        and ``step`` ``[N]``. ``terminated`` is set when acting from a terminal
        state; a run that stops without acting from a terminal state gets
        ``truncated = done = True`` on its last step (the recording ended).
    """
    observations = mdp.observations()
    rows = []
    for traj_id, run in enumerate(runs):
        if not run:
            raise ValueError(f"run {traj_id} is empty")
        for step, (state, action, next_state) in enumerate(run):
            if step + 1 < len(run) and run[step + 1][0] != next_state:
                raise ValueError(f"run {traj_id} step {step}: next_state {next_state} != next run state")
            if float(mdp.transition[state, action, next_state]) <= 0.0:
                raise ValueError(f"run {traj_id} step {step}: P({next_state}|{state},{action}) = 0")
            terminated = bool(mdp.terminal[state])
            truncated = step == len(run) - 1 and not terminated
            rows.append((state, action, next_state, terminated, truncated, traj_id, step))
    states, actions, next_states, terminated, truncated, traj_ids, steps = map(list, zip(*rows))
    num = len(rows)
    terminated_t = torch.tensor(terminated, dtype=torch.bool).reshape(num, 1)
    truncated_t = torch.tensor(truncated, dtype=torch.bool).reshape(num, 1)
    states_t = torch.tensor(states, dtype=torch.int64)
    return TensorDict(
        {
            "observation": observations[states_t],
            "action": torch.tensor(actions, dtype=torch.int64),
            "traj_id": torch.tensor(traj_ids, dtype=torch.int64),
            "step": torch.tensor(steps, dtype=torch.int64),
            "next": {
                "observation": observations[torch.tensor(next_states, dtype=torch.int64)],
                "reward": mdp.reward.to(torch.float32)[states_t].reshape(num, 1),
                "terminated": terminated_t,
                "truncated": truncated_t,
                "done": terminated_t | truncated_t,
            },
        },
        batch_size=[num],
    )


@dataclass
class GridworldExperiment:
    """A gridworld IRL problem: MDP, expert demonstrations and reward prior.

    Attributes:
        name: short identifier (``"d1"``, ``"d2"``).
        mdp: the MDP with the true (state-only) reward.
        demonstrations: ``[N]`` transition TensorDict (see :func:`demonstrations_from_runs`).
        prior_loc: ``[S]`` mean of the independent normal prior on ``R(s)``.
        prior_scale: ``[S]`` std of that prior.
        alpha: Boltzmann rationality coefficient of the expert (Eq. 1).
        description: the modelling choices, in words.
        decision_state: state whose apprentice decision the experiment is
            about (D.1: 8, cut through the unknown state 5 or go around), or None.

    Examples:
        >>> from torchrl_qvirl.envs import GridworldExperiment, gridworld_d2
        >>> exp = gridworld_d2()
        >>> isinstance(exp, GridworldExperiment), exp.name, exp.mdp.num_states
        (True, 'd2', 9)
        >>> exp.demonstrations.batch_size, exp.states[:5].tolist(), exp.actions[:5].tolist()
        (torch.Size([22]), [0, 3, 4, 5, 0], [2, 1, 1, 0, 2])
    """

    name: str
    mdp: TabularMDP
    demonstrations: TensorDict
    prior_loc: Tensor
    prior_scale: Tensor
    alpha: float = 1.0
    description: str = ""
    decision_state: int | None = None

    @property
    def states(self) -> Tensor:
        """``[N]`` int64 demonstrated states."""
        return self.demonstrations.get("observation").argmax(-1)

    @property
    def actions(self) -> Tensor:
        """``[N]`` int64 demonstrated actions."""
        return self.demonstrations.get("action")

    @property
    def next_states(self) -> Tensor:
        """``[N]`` int64 demonstrated successor states."""
        return self.demonstrations.get(("next", "observation")).argmax(-1)

    def make_env(self, max_steps: int | None = DEFAULT_MAX_STEPS, seed: int | None = None) -> TabularEnv:
        """A :class:`TabularEnv` simulating :attr:`mdp`."""
        return TabularEnv(self.mdp, max_steps=max_steps, seed=seed)


def _terminal_mask(*states: int) -> Tensor:
    terminal = torch.zeros(NUM_GRID_STATES, dtype=torch.bool)
    terminal[list(states)] = True
    return terminal


def _deterministic_run(start: int, actions: list[int]) -> list[tuple[int, int, int]]:
    run, state = [], start
    for action in actions:
        next_state = _move(state, action)
        run.append((state, action, next_state))
        state = next_state
    return run


def gridworld_d2() -> GridworldExperiment:
    """Appendix D.2: slippery 3x3 gridworld, all 9 rewards unknown.

    Slip 0.1, gamma 0.8, state 2 terminal; true rewards 100 at state 2, -30 at
    state 1 (obstacle), 0 elsewhere; prior ``N(0, 66^2)`` on every ``R(s)``;
    alpha 1. Five runs from state 0: ``0 -down-> 3 -right-> 4 -right-> 5 -up-> 2``;
    the third run slips once from 5 to 8 and recovers
    (``... 5 -up-> 8 -up-> 5 -up-> 2``). No step from the terminal state is
    recorded (the expert's action there is not observed).

    Examples:
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> exp = gridworld_d2()
        >>> exp.mdp.reward.tolist(), exp.mdp.gamma
        ([0.0, -30.0, 100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.8)
        >>> exp.prior_scale.unique().tolist()        # N(0, 66^2) on every reward
        [66.0]
    """
    reward = torch.zeros(NUM_GRID_STATES)
    reward[GOAL_STATE] = D2_GOAL_REWARD
    reward[D2_OBSTACLE_STATE] = D2_OBSTACLE_REWARD
    mdp = TabularMDP(
        transition=gridworld_transition(D2_SLIP),
        reward=reward,
        terminal=_terminal_mask(GOAL_STATE),
        gamma=D2_GAMMA,
        initial_state=0,
    )
    nominal = [(0, DOWN, 3), (3, RIGHT, 4), (4, RIGHT, 5), (5, UP, 2)]
    slipped = [(0, DOWN, 3), (3, RIGHT, 4), (4, RIGHT, 5), (5, UP, 8), (8, UP, 5), (5, UP, 2)]
    runs = [nominal, nominal, slipped, nominal, nominal]
    description = (
        "Appendix D.2 3x3 gridworld. Slip prob 0.1 (slip = uniform over 4 moves + stay), gamma 0.8, "
        "top-right state 2 terminal. True R: 100 at state 2, -30 at state 1 (obstacle), 0 elsewhere. "
        "Prior N(0, 66^2) independently on each R(s); alpha = 1. Demonstrations: 5 runs from state 0 "
        "along 0-down->3-right->4-right->5-up->2; run 3 (traj_id 2) slips once 5-up->8 and goes 8-up->5-up->2. "
        "22 (s, a) pairs; no action in the terminal state is recorded, so each run's last step is "
        "marked truncated (terminated=False)."
    )
    return GridworldExperiment(
        name="d2",
        mdp=mdp,
        demonstrations=demonstrations_from_runs(mdp, runs),
        prior_loc=torch.zeros(NUM_GRID_STATES),
        prior_scale=torch.full((NUM_GRID_STATES,), D2_PRIOR_SCALE),
        alpha=1.0,
        description=description,
    )


def gridworld_d1() -> GridworldExperiment:
    """Appendix D.1: deterministic 3x3 gridworld with one unknown reward (state 5).

    The paper's Figure 3 is not available, so the rewards and the demonstration are our choice:

    * true R: goal 30 at state 2 (terminal), hazard -3 at state 1 (top middle), -12 at the unknown
      state 5 (right middle), step cost -1 elsewhere; gamma 0.8, alpha 1, deterministic moves.
    * prior: ``N(R_true(s), 0.1^2)`` for ``s != 5``, ``N(-1, 10^2)`` for ``R(5)``.
    * one demonstration ``4 -up-> 1 -right-> 2``: from the centre, the expert enters the goal through
      the hazard rather than through 5 (both two steps), a soft upper bound ``R(5) <~ R(1)``. It does
      not visit 8 and is consistent with both cutting through 5 and going around from 8.

    Exact posterior of R(5) (1-D grid integration, the known rewards at their prior means): mean
    -10.0, std 6.0. At state 8, value iteration under the posterior-mean reward goes up
    (Q(8, up) = 10.2 > Q(8, left) = 8.3, paper: 8.0 vs 5.2) and under mean - 2 std goes left
    (Q(8, up) = 0.3 < Q(8, left) = 7.6, paper: 2.7 vs 5.2).

    A first design (demonstration 6-up->3-up->0-right->1-right->2, hazard -9) informed R(5) only
    through the greedy action at state 4 of Eq. 6: QVIRL's max-mean approximation then puts
    R(5) at the point where that argmax switches (-9.0 +- 1.1 vs exact -12.7 +- 5.3) and both of its
    apprentices cut through 5. The demonstration above informs R(5) through the likelihood at
    state 4 directly, which the Gaussian posterior represents.

    Examples:
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> exp = gridworld_d1()
        >>> exp.mdp.reward.tolist()                  # the goal 2, the hazard 1 and the unknown state 5
        [-1.0, -3.0, 30.0, -1.0, -1.0, -12.0, -1.0, -1.0, -1.0]
        >>> exp.prior_scale[5].item(), exp.decision_state
        (10.0, 8)
    """
    reward = torch.full((NUM_GRID_STATES,), D1_STEP_REWARD)
    reward[GOAL_STATE] = D1_GOAL_REWARD
    reward[D1_HAZARD_STATE] = D1_HAZARD_REWARD
    reward[D1_UNKNOWN_STATE] = D1_UNKNOWN_TRUE_REWARD
    mdp = TabularMDP(
        transition=gridworld_transition(0.0),
        reward=reward,
        terminal=_terminal_mask(GOAL_STATE),
        gamma=D1_GAMMA,
        initial_state=D1_START_STATE,
    )
    prior_loc = reward.clone()
    prior_loc[D1_UNKNOWN_STATE] = D1_UNKNOWN_PRIOR_LOC
    prior_scale = torch.full((NUM_GRID_STATES,), D1_KNOWN_PRIOR_SCALE)
    prior_scale[D1_UNKNOWN_STATE] = D1_UNKNOWN_PRIOR_SCALE
    runs = [_deterministic_run(D1_START_STATE, [UP, RIGHT])]
    description = (
        "Appendix D.1 illustrative 3x3 gridworld (rewards/demo chosen by us; Figure 3 unavailable). "
        "Deterministic moves, gamma 0.8, alpha 1, state 2 terminal. True R: 30 at goal 2, -3 at the hazard 1, "
        "-12 at the unknown right-middle state 5, -1 elsewhere. Prior N(R_true, 0.1^2) except R(5) ~ N(-1, 10^2). "
        "One demonstration 4-up->1-right->2: from the centre the expert enters the goal through the hazard 1 "
        "rather than through 5 (equally short), a soft upper bound R(5) <~ R(1); it never visits 8, and it is "
        "consistent with both cutting through 5 and going around from state 8. Exact posterior (1-D grid "
        "integration over R(5), the other rewards at their prior means): R(5) mean -10.0, std 6.0; at state 8 "
        "the mean-reward apprentice goes up (Q(8,up)=10.2 vs Q(8,left)=8.3) and the mean-2std apprentice goes "
        "left (Q(8,up)=0.3 vs Q(8,left)=7.6)."
    )
    return GridworldExperiment(
        name="d1",
        mdp=mdp,
        demonstrations=demonstrations_from_runs(mdp, runs),
        prior_loc=prior_loc,
        prior_scale=prior_scale,
        alpha=1.0,
        description=description,
        decision_state=D1_DECISION_STATE,
    )


#: Experiment factories by name (``gridworld_experiment``).
GRIDWORLD_EXPERIMENTS = {"d1": gridworld_d1, "d2": gridworld_d2}


def gridworld_experiment(name: str) -> GridworldExperiment:
    """The appendix-D experiment ``"d1"`` or ``"d2"``.

    Examples:
        >>> from torchrl_qvirl.envs import gridworld_experiment
        >>> gridworld_experiment("d1").name, gridworld_experiment("d2").demonstrations.batch_size[0]
        ('d1', 22)
    """
    if name not in GRIDWORLD_EXPERIMENTS:
        raise ValueError(f"unknown gridworld experiment {name!r}; choose from {sorted(GRIDWORLD_EXPERIMENTS)}")
    return GRIDWORLD_EXPERIMENTS[name]()
