"""The point-mass hazard env (TorchRL specs, dynamics, rewards, seeding, arguments), its batched simulator and the
scripted expert that goes around the hazard."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl.envs import PointMassHazardEnv, make_point_mass_hazard_env, simulate_point_mass
from torchrl_qvirl.envs.point_mass_hazard import cell_centre, cell_of, in_goal, in_hazard
from torchrl_qvirl.experts import PointMassHazardExpert

STEP = 1.0 / 7


def _act(env, td, action):
    return env.step(td.set("action", torch.tensor(action, dtype=torch.float32)))["next"].clone()


def test_specs_pass_torchrl_checks():
    check_env_specs(PointMassHazardEnv(seed=0))
    env = make_point_mass_hazard_env([(2, 0)], max_steps=7, seed=1)
    check_env_specs(env)
    assert env.batch_locked and env.batch_size == torch.Size([])
    assert env.action_spec.shape == (2,) and float(env.action_spec.space.low.min()) == -1.0
    rollout = env.rollout(100)  # random actions from (2, 0) do not reach the goal in 7 steps
    assert rollout.shape == (7,) and bool(rollout["next", "truncated"][-1]) and rollout["next", "step_count"][-1].item() == 7


def test_cells_and_coordinates():
    torch.testing.assert_close(cell_centre(3, 6), torch.tensor([6.5 / 7, 3.5 / 7]))   # x along columns, y along rows
    assert cell_of(torch.tensor([[6.5 / 7, 3.5 / 7], [1.0, 1.0], [0.0, 0.0]])).tolist() == [[3, 6], [6, 6], [0, 0]]
    assert in_goal(cell_centre(3, 6)) and not in_goal(cell_centre(6, 3))
    assert in_hazard(cell_centre(2, 2)) and in_hazard(cell_centre(4, 4)) and not in_hazard(cell_centre(1, 2))
    assert not in_hazard(cell_centre(3, 5)) and not in_hazard(cell_centre(5, 3))


def test_a_step_moves_by_step_size_times_action_within_the_noise():
    env = PointMassHazardEnv([(0, 0)], slip_std=0.02, seed=0)
    moves = []
    for seed in range(100):
        env.set_seed(seed)
        td = env.reset()
        start = td["observation"].clone()
        moves.append(_act(env, td, [0.5, 1.0])["observation"] - start)
    moves = torch.stack(moves)
    expected = torch.tensor([0.5 * STEP, STEP])
    assert (moves.mean(0) - expected).abs().max() < 0.01               # 5 standard errors of 0.002
    assert 0.012 < float(moves.std(0).mean()) < 0.028                  # the slip's std 0.02
    exact = PointMassHazardEnv([(0, 0)], slip_std=0.0, seed=0)
    td = exact.reset()
    torch.testing.assert_close(_act(exact, td, [3.0, -1.0])["observation"], torch.tensor([0.5 / 7 + STEP, 0.0]))  # clipped


def test_entering_the_goal_terminates_with_the_goal_reward():
    env = make_point_mass_hazard_env([(3, 5)], slip_std=0.0, seed=0)
    td = env.reset()
    nxt = env.step(td.set("action", torch.tensor([1.0, 0.0])))["next"]
    assert nxt["reward"].item() == 1.0 and bool(nxt["terminated"]) and bool(nxt["done"]) and not bool(nxt["truncated"])
    assert not bool(nxt["hazard"])


def test_a_step_in_the_hazard_costs_and_is_flagged():
    env = PointMassHazardEnv([(3, 3)], slip_std=0.0, seed=0)
    td = env.reset()
    assert not bool(td["hazard"])
    nxt = _act(env, td, [0.0, -1.0])                                    # from (3, 3) up into (2, 3): started in the hazard
    assert nxt["reward"].item() == -1.0 and bool(nxt["hazard"]) and not bool(nxt["terminated"])
    nxt = _act(env, nxt, [0.0, -1.0])                                   # from (2, 3) up to (1, 3): still started inside
    assert nxt["reward"].item() == -1.0 and bool(nxt["hazard"])
    nxt = _act(env, nxt, [0.0, -1.0])                                   # from (1, 3): outside
    assert nxt["reward"].item() == pytest.approx(-0.05) and not bool(nxt["hazard"])


def test_seeding_reproduces_a_rollout_and_uniform_resets_avoid_goal_and_hazard():
    def rollout(seed):
        env = make_point_mass_hazard_env(max_steps=20, seed=seed)
        torch.manual_seed(123)  # the random actions
        return env.rollout(20)

    a, b, c = rollout(0), rollout(0), rollout(1)
    assert torch.equal(a["next", "observation"], b["next", "observation"]) and torch.equal(a["observation"][0], b["observation"][0])
    assert not torch.equal(a["next", "observation"], c["next", "observation"])
    env = PointMassHazardEnv(seed=0)
    starts = torch.stack([env.reset()["observation"] for _ in range(300)])
    assert not in_hazard(starts).any() and not in_goal(starts).any()
    assert torch.unique(starts, dim=0).shape[0] == 49 - 9 - 1          # every other cell centre, and only those


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="outside the 7x7 grid"):
        PointMassHazardEnv([(7, 0)])
    with pytest.raises(ValueError, match="is the goal"):
        PointMassHazardEnv([(3, 6)])
    with pytest.raises(ValueError, match="at least one"):
        PointMassHazardEnv([])
    with pytest.raises(ValueError, match="step_size must be positive"):
        PointMassHazardEnv(step_size=0.0)
    with pytest.raises(ValueError, match="slip_std must be >= 0"):
        PointMassHazardEnv(slip_std=-0.1)
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        make_point_mass_hazard_env(max_steps=0)


def test_the_batched_simulator_follows_the_env():
    """Without slip the env's rollout and :func:`simulate_point_mass` give the same path and return."""
    expert = PointMassHazardExpert()
    env = make_point_mass_hazard_env([(0, 0)], max_steps=30, slip_std=0.0, seed=0)
    rollout = env.rollout(30, expert, break_when_any_done=True)
    sim = simulate_point_mass(expert, cell_centre(0, 0)[None], max_steps=30, slip_std=0.0)
    length = int(sim["length"])
    assert length == rollout.shape[0] and bool(sim["reached_goal"]) and bool(rollout["next", "terminated"][-1])
    torch.testing.assert_close(sim["positions"][1:length + 1, 0], rollout["next", "observation"])
    assert float(sim["return"]) == pytest.approx(float(rollout["next", "reward"].sum()), abs=1e-5)
    still = TensorDictModule(lambda o: torch.zeros_like(o), ["observation"], ["action"])
    out = simulate_point_mass(still, cell_centre(3, 3).expand(4, 2), max_steps=5, slip_std=0.0)
    assert out["hazard_visit"].all() and out["return"].tolist() == [-5.0] * 4 and not out["reached_goal"].any()


def test_the_expert_goes_around_the_hazard_from_every_start():
    expert = PointMassHazardExpert()
    for cell in ((0, 0), (1, 0), (5, 0), (6, 0), (2, 0), (3, 0), (4, 0)):
        out = simulate_point_mass(expert, cell_centre(*cell).expand(200, 2), generator=torch.Generator().manual_seed(0))
        assert out["reached_goal"].all() and out["hazard_visit"].double().mean() < 0.02, cell
        assert out["length"].double().mean() < 12
    action = expert(TensorDict(observation=cell_centre(3, 0)[None], batch_size=[1]))["action"]
    assert action[0, 1] != 0                                            # from (3, 0) it leaves the hazard's row
