"""The 7x7 hazard gridworld: dynamics, demonstrations that go around the hazard, test starts whose
shortest paths cross it, the TorchRL env, and the episode statistics (simulated vs exact)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl.envs.gridworld import gridworld_transition
from torchrl_qvirl.envs.hazard_gridworld import (
    HAZARD_GRID_SIZE,
    episode_statistics,
    exact_episode_statistics,
    grid_transition,
    hazard_gridworld,
    shortest_path_length,
)

SIZE = HAZARD_GRID_SIZE
NUM_STATES = SIZE * SIZE


@pytest.fixture(scope="module")
def experiment():
    return hazard_gridworld(seed=0)


def test_the_layout(experiment):
    """The 3x3 hazard block in the middle, the goal on the right edge, expert and test starts on the left edge."""
    exp = experiment
    cells = lambda mask: {divmod(int(s), SIZE) for s in torch.nonzero(mask).reshape(-1)}  # noqa: E731
    assert cells(exp.hazard) == {(r, c) for r in (2, 3, 4) for c in (2, 3, 4)}
    assert exp.cell(exp.goal) == (3, 6) and cells(exp.mdp.terminal) == {(3, 6)}
    assert [exp.cell(s) for s in exp.expert_starts] == [(0, 0), (1, 0), (5, 0), (6, 0)]
    assert [exp.cell(s) for s in exp.test_starts] == [(2, 0), (3, 0), (4, 0)]
    reward = exp.mdp.reward
    assert reward[exp.goal].item() == 1.0 and (reward[exp.hazard] == -1.0).all()
    others = ~exp.hazard & ~exp.mdp.terminal
    assert torch.allclose(reward[others], torch.tensor(-0.05)) and int(others.sum()) == NUM_STATES - 10
    torch.testing.assert_close(exp.prior_loc, torch.zeros(NUM_STATES))
    torch.testing.assert_close(exp.prior_scale, torch.ones(NUM_STATES))  # vague: N(0, 1) on every reward
    assert exp.mdp.gamma == pytest.approx(0.9) and exp.alpha == pytest.approx(10.0)


def test_dynamics_rows_sum_to_one_with_slip():
    transition = grid_transition(SIZE, 0.1)
    assert transition.shape == (NUM_STATES, 4, NUM_STATES)
    torch.testing.assert_close(transition.sum(-1), torch.ones(NUM_STATES, 4))
    # interior cell, intended move: 1 - slip + slip / 5; each other move slip / 5; staying slip / 5
    centre = 3 * SIZE + 3
    assert transition[centre, 1, centre + 1].item() == pytest.approx(0.92)
    assert transition[centre, 1, centre - 1].item() == pytest.approx(0.02)
    assert transition[centre, 1, centre].item() == pytest.approx(0.02)
    # a corner: moving into the wall stays put, with the two off-grid slips adding to staying
    assert transition[0, 0, 0].item() == pytest.approx(0.9 + 3 * 0.02)


def test_grid_transition_matches_the_3x3_gridworld():
    torch.testing.assert_close(grid_transition(3, 0.1), gridworld_transition(0.1))


def test_demonstrations_never_visit_the_hazard(experiment):
    for seed in (0, 1, 2):
        exp = experiment if seed == 0 else hazard_gridworld(seed=seed)
        visited = torch.cat([exp.states, exp.next_states])
        assert not exp.hazard[visited].any(), seed
        starts = exp.demonstrations.get("observation")[exp.demonstrations.get("step") == 0].argmax(-1)
        assert set(starts.tolist()) == set(exp.expert_starts)
        assert torch.equal(exp.mdp.terminal.nonzero().reshape(-1), torch.tensor([exp.goal]))
        assert exp.demonstrations.get(("next", "terminated")).any()


def test_seeds_give_different_demonstrations():
    a, b = hazard_gridworld(seed=0), hazard_gridworld(seed=1)
    same_length = a.demonstrations.shape == b.demonstrations.shape
    assert not (same_length and torch.equal(a.states, b.states) and torch.equal(a.next_states, b.next_states))
    again = hazard_gridworld(seed=0)
    assert torch.equal(a.states, again.states) and torch.equal(a.next_states, again.next_states)


def test_every_shortest_path_from_a_test_start_crosses_the_hazard(experiment):
    exp = experiment
    assert not set(exp.test_starts) & set(exp.expert_starts)
    assert not set(exp.test_starts) & set(exp.states.tolist())  # no demonstration passes a test start
    for start in exp.test_starts:
        open_length = shortest_path_length(SIZE, start, exp.goal)
        around = shortest_path_length(SIZE, start, exp.goal, blocked=exp.hazard)
        assert open_length is not None and around is not None
        assert around > open_length, start
    for start in exp.expert_starts:  # the expert's starts have a shortest path around the hazard
        assert shortest_path_length(SIZE, start, exp.goal, blocked=exp.hazard) == shortest_path_length(SIZE, start, exp.goal)


def test_the_optimal_policy_goes_around_the_hazard_from_the_test_starts(experiment):
    exp = experiment
    policy = exp.mdp.optimal_q().argmax(-1)
    for start in exp.test_starts:
        stats = exact_episode_statistics(exp.mdp, policy, start, exp.hazard)
        assert stats["hazard_probability"] < 0.1  # only slips take it in
        assert stats["goal_probability"] == pytest.approx(1.0, abs=1e-6)


def test_check_env_specs_passes(experiment):
    env = experiment.make_env(seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (NUM_STATES,)
    start = experiment.test_starts[0]
    td = env.reset(TensorDict({"observation": torch.eye(NUM_STATES)[start]}, batch_size=[]), set_state=True)
    assert env.current_state == start
    td["action"] = torch.tensor(0)
    out = env.step(td)
    assert out["next", "reward"].item() == pytest.approx(float(experiment.mdp.reward[start]))


def test_simulated_episodes_match_the_exact_statistics(experiment):
    exp = experiment
    # a policy that walks straight right: through the hazard from the middle test start
    policy = torch.full((NUM_STATES,), 1, dtype=torch.int64)
    start = exp.test_starts[1]
    num = 4000
    sim = episode_statistics(exp.mdp, policy, start, exp.hazard, num, generator=torch.Generator().manual_seed(0))
    exact = exact_episode_statistics(exp.mdp, policy, start, exp.hazard)
    assert exact["hazard_probability"] > 0.9
    rate = sim["hazard_visit"].double().mean().item()
    p = exact["hazard_probability"]
    assert abs(rate - p) < 4.5 * (p * (1 - p) / num) ** 0.5 + 1e-3
    ret = sim["return"]
    assert abs(ret.mean().item() - exact["expected_return"]) < 4.5 * ret.std().item() / num**0.5
    disc = sim["discounted_return"]
    assert abs(disc.mean().item() - exact["expected_discounted_return"]) < 4.5 * disc.std().item() / num**0.5
    assert sim["reached_goal"].double().mean().item() == pytest.approx(exact["goal_probability"], abs=0.03)


def test_simulated_episodes_follow_the_tabular_env_conventions(experiment):
    """An episode from the goal's neighbour: one step cost, then the goal's reward once, then done."""
    exp = experiment
    policy = torch.full((NUM_STATES,), 1, dtype=torch.int64)
    start = exp.goal - 1
    sim = episode_statistics(exp.mdp, policy, start, exp.hazard, 2000, generator=torch.Generator().manual_seed(1))
    two_steps = sim["length"] == 2
    assert two_steps.double().mean().item() > 0.85
    expected = float(exp.mdp.reward[start] + exp.mdp.reward[exp.goal])
    torch.testing.assert_close(sim["return"][two_steps], torch.full((int(two_steps.sum()),), expected, dtype=torch.float64))
    assert sim["reached_goal"][two_steps].all() and not sim["hazard_visit"][two_steps].any()
    stuck = ~sim["reached_goal"]  # slipped onto the right edge above or below the goal: "right" stays put
    assert (sim["length"][stuck] == 50).all() and stuck.any()
    assert sim["hazard_visit"].any()  # a slip left from the goal's neighbour enters the hazard (p = 0.02)


def test_tabular_env_rollouts_agree_with_the_exact_statistics(experiment):
    """The TorchRL env and :func:`exact_episode_statistics` describe the same episodes."""
    exp = experiment
    policy = torch.full((NUM_STATES,), 1, dtype=torch.int64)  # straight right

    def act(td):
        td["action"] = policy[td["observation"].argmax(-1)]
        return td

    start = exp.test_starts[0]
    env = exp.make_env(seed=0)
    num, hazard_visits, returns = 300, 0, []
    for _ in range(num):
        td0 = env.reset(TensorDict({"observation": torch.eye(NUM_STATES)[start]}, batch_size=[]), set_state=True)
        rollout = env.rollout(50, act, auto_reset=False, tensordict=td0, break_when_any_done=True)
        states = torch.cat([rollout["observation"].argmax(-1), rollout["next", "observation"].argmax(-1)])
        hazard_visits += int(exp.hazard[states].any())
        returns.append(rollout["next", "reward"].sum().item())
    exact = exact_episode_statistics(exp.mdp, policy, start, exp.hazard)
    p = exact["hazard_probability"]
    assert abs(hazard_visits / num - p) < 4.5 * (p * (1 - p) / num) ** 0.5 + 1e-3
    returns = torch.tensor(returns)
    assert abs(returns.mean().item() - exact["expected_return"]) < 4.5 * returns.std().item() / num**0.5 + 1e-6
