"""Gridworld environment, transition tensor, App. D experiments and TabularMDP validation."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl.envs import (
    TabularEnv,
    TabularMDP,
    gridworld_d1,
    gridworld_d2,
    gridworld_transition,
)
from torchrl_qvirl.planning import value_iteration
from torchrl_qvirl.envs.gridworld import DOWN, LEFT, RIGHT, UP, gridworld_experiment

NUM_STATES, NUM_ACTIONS = 9, 4
#: Expected deterministic successor of every (state, action), written out by hand
#: (actions: up, right, down, left; off-grid moves stay).
EXPECTED_NEXT = {
    0: (0, 1, 3, 0),
    1: (1, 2, 4, 0),
    2: (2, 2, 5, 1),
    3: (0, 4, 6, 3),
    4: (1, 5, 7, 3),
    5: (2, 5, 8, 4),
    6: (3, 7, 6, 6),
    7: (4, 8, 7, 6),
    8: (5, 8, 8, 7),
}
#: Monte-Carlo sample size for the slip test and the z-score tolerance.
NUM_MC_STEPS = 4000
MC_Z = 4.5


def _one_hot(state: int) -> torch.Tensor:
    return torch.eye(NUM_STATES)[state]


def _step_from(env: TabularEnv, state: int, action: int) -> TensorDict:
    td = env.reset(TensorDict({"observation": _one_hot(state)}, batch_size=[]), set_state=True)
    td["action"] = torch.tensor(action)
    return env.step(td)


@pytest.mark.parametrize("factory", [gridworld_d1, gridworld_d2])
def test_check_env_specs(factory):
    env = factory().make_env(seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (NUM_STATES,)
    assert env.action_spec.shape == () and env.action_spec.dtype == torch.int64
    assert env.action_spec.space.n == NUM_ACTIONS
    assert env.reward_spec.shape == (1,)
    rollout = env.rollout(20)
    assert rollout["observation"].dtype == torch.float32
    assert torch.equal(rollout["observation"].sum(-1), torch.ones(rollout.shape[0]))
    assert rollout["next", "terminated"].dtype == torch.bool


def test_deterministic_transition_and_walls():
    transition = gridworld_transition(0.0)
    assert transition.shape == (NUM_STATES, NUM_ACTIONS, NUM_STATES)
    assert transition.dtype == torch.float32
    for state, successors in EXPECTED_NEXT.items():
        for action, next_state in enumerate(successors):
            assert torch.equal(transition[state, action], _one_hot(next_state)), (state, action)


def test_env_steps_follow_deterministic_moves():
    env = gridworld_d1().make_env(seed=0)
    for state, successors in EXPECTED_NEXT.items():
        if state == 2:  # terminal; covered by test_terminal_handling
            continue
        for action, next_state in enumerate(successors):
            out = _step_from(env, state, action)
            assert int(out["next", "observation"].argmax()) == next_state, (state, action)
            assert env.current_state == next_state


def test_slip_probabilities_analytic():
    slip = 0.1
    transition = gridworld_transition(slip)
    torch.testing.assert_close(transition.sum(-1), torch.ones(NUM_STATES, NUM_ACTIONS))
    # Centre, up: intended 1 - slip + slip/5, each other outcome (right, down, left, stay) slip/5.
    expected = torch.zeros(NUM_STATES)
    expected[[1, 5, 7, 3, 4]] = slip / 5
    expected[1] += 1 - slip
    torch.testing.assert_close(transition[4, UP], expected)
    # Corner 0, up: off-grid intended move stays; slip outcomes stay, up(stay), left(stay), right, down.
    expected = torch.zeros(NUM_STATES)
    expected[0] = 1 - slip + 3 * slip / 5
    expected[1] = expected[3] = slip / 5
    torch.testing.assert_close(transition[0, UP], expected)


def test_slip_sampling_matches_transition():
    experiment = gridworld_d2()
    env = experiment.make_env(seed=123)
    expected = experiment.mdp.transition[4, RIGHT].double()
    counts = torch.zeros(NUM_STATES, dtype=torch.float64)
    for _ in range(NUM_MC_STEPS):
        counts[int(_step_from(env, 4, RIGHT)["next", "observation"].argmax())] += 1
    freq = counts / NUM_MC_STEPS
    se = (expected * (1 - expected) / NUM_MC_STEPS).sqrt().clamp_min(1e-12)
    assert ((freq - expected).abs() <= MC_Z * se).all(), (freq, expected)
    assert counts[expected == 0].sum() == 0


def test_seeding_is_reproducible():
    def trajectory(seed):
        env = gridworld_d2().make_env(seed=seed)
        return [int(_step_from(env, 4, UP)["next", "observation"].argmax()) for _ in range(200)]

    assert trajectory(7) == trajectory(7)
    assert trajectory(7) != trajectory(8)


def test_terminal_handling_and_rewards():
    experiment = gridworld_d2()
    env = experiment.make_env(seed=0)
    reward = experiment.mdp.reward
    out = _step_from(env, 2, LEFT)  # acting from the terminal goal collects R(2) once and terminates
    assert out["next", "reward"].item() == reward[2].item() == 100.0
    assert out["next", "terminated"].item() and out["next", "done"].item()
    assert not out["next", "truncated"].item()
    out = _step_from(env, 1, DOWN)  # reward of the state acted from
    assert out["next", "reward"].item() == -30.0
    assert not out["next", "terminated"].item() and not out["next", "done"].item()
    # Q(terminal, a) = R(terminal): consistent with the env's one-step episode from the goal.
    q = experiment.mdp.optimal_q()
    torch.testing.assert_close(q[2], torch.full((NUM_ACTIONS,), 100.0))
    # A rollout stops at the terminal step.
    rollout = gridworld_d1().make_env(seed=0).rollout(
        50, policy=lambda td: td.set("action", torch.tensor(UP if td["observation"].argmax() in (4, 7) else RIGHT))
    )
    states = rollout["observation"].argmax(-1).tolist()
    assert states == [4, 1, 2]  # D.1 starts in the centre (the demonstration's first state)
    assert rollout["next", "terminated"].squeeze(-1).tolist() == [False] * 2 + [True]
    assert rollout["next", "reward"].squeeze(-1).tolist() == [-1.0, -3.0, 30.0]


def test_truncation_after_max_steps():
    env = TabularEnv(gridworld_d1().mdp, max_steps=3, seed=0)
    rollout = env.rollout(10, policy=lambda td: td.set("action", torch.tensor(LEFT)))  # 6 -left-> 6 (wall)
    assert rollout.shape == (3,)
    assert rollout["next", "truncated"].squeeze(-1).tolist() == [False, False, True]
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "done"].squeeze(-1).tolist() == [False, False, True]
    with pytest.raises(ValueError, match="max_steps"):
        TabularEnv(gridworld_d1().mdp, max_steps=0)


def test_reset_set_state_validates_observation():
    env = gridworld_d1().make_env(seed=0)
    assert int(env.reset()["observation"].argmax()) == gridworld_d1().mdp.initial_state == 4
    with pytest.raises(ValueError, match="one-hot"):
        env.reset(TensorDict({"observation": torch.full((NUM_STATES,), 0.5)}, batch_size=[]), set_state=True)


@pytest.mark.parametrize("factory", [gridworld_d1, gridworld_d2])
def test_demonstrations_consistent_with_dynamics(factory):
    experiment = factory()
    demos = experiment.demonstrations
    mdp = experiment.mdp
    num = demos.shape[0]
    assert demos["observation"].shape == (num, NUM_STATES) and demos["observation"].dtype == torch.float32
    assert demos["action"].shape == (num,) and demos["action"].dtype == torch.int64
    for key in ("terminated", "truncated", "done"):
        assert demos["next", key].shape == (num, 1) and demos["next", key].dtype == torch.bool
    states, actions, next_states = experiment.states, experiment.actions, experiment.next_states
    assert (mdp.transition[states, actions, next_states] > 0).all()
    torch.testing.assert_close(demos["next", "reward"].squeeze(-1), mdp.reward[states])
    assert not mdp.terminal[states].any()  # the expert's action in the goal is not observed
    for traj in demos["traj_id"].unique():
        run = demos["traj_id"] == traj
        steps = demos["step"][run]
        assert torch.equal(steps, torch.arange(run.sum()))
        assert torch.equal(states[run][1:], next_states[run][:-1])  # runs are contiguous
        assert next_states[run][-1] == 2  # each run ends by entering the goal
        assert demos["next", "truncated"][run].squeeze(-1).tolist() == [False] * (int(run.sum()) - 1) + [True]
    assert torch.equal(demos["next", "done"], demos["next", "terminated"] | demos["next", "truncated"])


def test_d2_demonstrations_match_the_paper():
    experiment = gridworld_d2()
    nominal = [(0, DOWN), (3, RIGHT), (4, RIGHT), (5, UP)]
    slipped = [(0, DOWN), (3, RIGHT), (4, RIGHT), (5, UP), (8, UP), (5, UP)]
    expected = nominal * 2 + slipped + nominal * 2
    assert list(zip(experiment.states.tolist(), experiment.actions.tolist())) == expected
    assert experiment.next_states.tolist()[8:14] == [3, 4, 5, 8, 5, 2]
    assert experiment.demonstrations["traj_id"].unique().numel() == 5
    mdp = experiment.mdp
    assert mdp.gamma == 0.8 and mdp.terminal.nonzero().flatten().tolist() == [2]
    assert mdp.reward.tolist() == [0.0, -30.0, 100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    torch.testing.assert_close(mdp.transition, gridworld_transition(0.1))
    assert experiment.prior_loc.tolist() == [0.0] * NUM_STATES
    assert experiment.prior_scale.tolist() == [66.0] * NUM_STATES
    # The expert's actions are optimal under the true reward (the slip step included).
    q = mdp.optimal_q()
    assert (q[experiment.states, experiment.actions] == q[experiment.states].amax(-1)).all()


def test_d1_design_reproduces_the_papers_decisions():
    """Exact 1-D posterior over R(5) (other rewards at their tight prior means) by grid integration."""
    experiment = gridworld_d1()
    mdp = experiment.mdp
    assert experiment.decision_state == 8 and 8 not in experiment.states.tolist()
    assert 5 not in experiment.states.tolist()
    q_true = value_iteration(mdp.transition.double(), mdp.reward.double(), mdp.terminal, mdp.gamma)
    assert torch.allclose(q_true[experiment.states, experiment.actions], q_true[experiment.states].amax(-1))
    grid = torch.linspace(-60.0, 50.0, 2201, dtype=torch.float64)
    rewards = experiment.prior_loc.double().repeat(grid.numel(), 1)
    rewards[:, 5] = grid
    q = value_iteration(mdp.transition.double(), rewards, mdp.terminal, mdp.gamma)
    log_lik = torch.log_softmax(q, -1)[:, experiment.states, experiment.actions].sum(-1)
    log_prior = -0.5 * ((grid - experiment.prior_loc[5]) / experiment.prior_scale[5]) ** 2
    weights = torch.softmax(log_lik + log_prior, 0)
    mean = (weights * grid).sum()
    std = (weights * (grid - mean) ** 2).sum().sqrt()
    assert -11.0 < mean < -9.0 and 5.5 < std < 6.5, (mean, std)  # measured -10.03, 5.96

    def q8(reward_5, shift):
        reward = experiment.prior_loc.double() - shift * experiment.prior_scale.double()
        reward[5] = reward_5
        return value_iteration(mdp.transition.double(), reward, mdp.terminal, mdp.gamma)[8]

    at_mean = q8(mean, 0.0)
    risk_averse = q8(mean - 2 * std, 2.0)
    assert at_mean.argmax() == UP and at_mean[UP] - at_mean[LEFT] > 1.5
    assert risk_averse.argmax() == LEFT and risk_averse[LEFT] - risk_averse[UP] > 2.0
    # measured 10.2 vs 8.3 (paper's design: 8.0 vs 5.2); mean - 2 std: 0.3 vs 7.6
    assert math.isclose(float(at_mean[UP]), 10.2, abs_tol=0.3) and math.isclose(float(at_mean[LEFT]), 8.3, abs_tol=0.3)


def test_gridworld_experiment_lookup():
    assert gridworld_experiment("d1").name == "d1" and gridworld_experiment("d2").name == "d2"
    assert gridworld_experiment("d2").decision_state is None
    with pytest.raises(ValueError, match="unknown gridworld experiment"):
        gridworld_experiment("d3")


def _valid_mdp_kwargs():
    return dict(
        transition=gridworld_transition(0.0),
        reward=torch.zeros(NUM_STATES),
        terminal=torch.zeros(NUM_STATES, dtype=torch.bool),
        gamma=0.9,
        initial_state=0,
    )


@pytest.mark.parametrize(
    "field, value",
    [
        ("transition", torch.ones(NUM_STATES, NUM_ACTIONS)),
        ("transition", torch.ones(NUM_STATES, NUM_ACTIONS, NUM_STATES)),
        ("transition", torch.ones(NUM_STATES, NUM_ACTIONS, NUM_STATES, dtype=torch.int64)),
        ("transition", 2 * gridworld_transition(0.0) - gridworld_transition(0.5)),
        ("reward", torch.zeros(NUM_STATES + 1)),
        ("reward", torch.zeros(NUM_STATES, dtype=torch.int64)),
        ("terminal", torch.zeros(NUM_STATES)),
        ("terminal", torch.zeros(NUM_STATES - 1, dtype=torch.bool)),
        ("gamma", 1.0),
        ("gamma", -0.1),
        ("initial_state", NUM_STATES),
    ],
)
def test_tabular_mdp_rejects_bad_inputs(field, value):
    kwargs = _valid_mdp_kwargs()
    kwargs[field] = value
    with pytest.raises(ValueError, match=f"TabularMDP.{field}"):
        TabularMDP(**kwargs)


def test_tabular_mdp_properties():
    mdp = TabularMDP(**_valid_mdp_kwargs())
    assert mdp.num_states == NUM_STATES and mdp.num_actions == NUM_ACTIONS
    obs = mdp.observations()
    assert obs.dtype == torch.float32 and torch.equal(obs, torch.eye(NUM_STATES))
