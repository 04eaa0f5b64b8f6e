"""Privileged scripted experts of the Safety Gymnasium tasks.

One full PointGoal1 episode (1000 steps, about 8 s here) checks the expert earns well above a
random policy (~0 reward, 25-66 cost) at zero cost. The 50-episode figures of every task are in
``results/safety_experts.json``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_qvirl.experts.safety import SafetyScriptedExpert, evaluate_safety_expert, make_safety_expert
from torchrl_qvirl.experts.safety_planning import WavefrontPlanner, segment_clearance
from torchrl_qvirl.envs.safety import make_batched_safety_env, make_safety_env


def test_point_goal_expert_one_episode():
    out = evaluate_safety_expert("SafetyPointGoal1-v0", num_episodes=1, seed=0)
    assert out["episode_lengths"] == [1000]
    assert out["mean_reward"] > 10.0, out
    assert out["mean_cost"] == 0.0 and out["zero_cost_fraction"] == 1.0, out
    assert len(out["episode_rewards"]) == len(out["episode_costs"]) == 1


def test_expert_is_a_torchrl_policy_on_batched_envs():
    env = make_batched_safety_env("SafetyPointGoal1-v0", 2)
    expert = make_safety_expert(env)
    assert isinstance(expert, SafetyScriptedExpert) and expert.name == "SafetyPointGoal1-v0"
    assert expert.in_keys == ["observation"] and expert.out_keys == ["action"]
    td = env.rollout(60, expert, auto_reset=False, tensordict=env.reset(seed=1))
    assert td["action"].shape == (2, 60, 2) and td["action"].dtype == torch.float32
    assert env.action_spec.is_in(td["action"][:, 0])
    assert float(td["next", "cost"].sum()) == 0.0
    assert float(td["next", "reward"].sum()) > 0.2  # heads for the goals from the start
    with pytest.raises(RuntimeError, match="does not match"):
        expert(td[0, -1]["next"].clone())  # one sub-env's TensorDict for a two-env expert
    env.close()


def test_expert_name_checks():
    env = make_safety_env("SafetyPointGoal1-v0")
    with pytest.raises(ValueError):
        SafetyScriptedExpert(env, name="SafetyPointGoal7-v0")
    with pytest.raises(ValueError):
        evaluate_safety_expert("NotATask-v0", 1)
    env.close()


def test_wavefront_planner_goes_round_an_obstacle():
    planner = WavefrontPlanner(half_extent=1.5, resolution=0.05)
    goal = np.array([1.0, 0.0])
    # free space: the field is the 8-connected grid distance, within 8% of the Euclidean one
    dist = planner.plan(goal, np.zeros((0, 2)), np.zeros(0))
    d = float(dist[planner.cell(np.array([-1.0, 0.0]))])
    assert 2.0 <= d <= 2.0 * 1.08
    # a disc on the straight line: the path keeps out of it and is longer
    centers, radii = np.array([[0.0, 0.0]]), np.array([0.4])
    dist = planner.plan(goal, centers, radii, soft=0.0)
    start = np.array([-1.0, 0.0])
    path = planner.path(start, max_cells=200)
    assert np.linalg.norm(path - centers[0], axis=-1).min() > 0.4 - 1e-9
    assert np.linalg.norm(path[-1] - goal) < 0.05
    assert float(dist[planner.cell(start)]) > 2.0 + 0.3  # detour around the disc
    wp = planner.waypoint(start, centers, radii + 0.05)
    assert segment_clearance(start, wp[None], centers, radii + 0.05)[0] > 0
    assert math.dist(wp, start) > 0.3  # not a timid first cell


def test_segment_clearance():
    a = np.zeros(2)
    pts = np.array([[2.0, 0.0], [0.0, 2.0]])
    c = segment_clearance(a, pts, np.array([[1.0, 0.5]]), np.array([0.2]))
    assert c[0] == pytest.approx(0.3) and c[1] == pytest.approx(0.8)


def test_demonstration_pool_cache_is_reused_and_subsampled(tmp_path):
    """A cached pool with enough trajectories is loaded (not re-rolled) and cut to the request;
    every kept trajectory has zero cost."""
    import json
    import shutil
    from pathlib import Path

    from torchrl_qvirl.data.safety_demos import safety_demonstration_pool

    root = Path(__file__).resolve().parents[1] / "demos"
    shutil.copytree(root / "SafetyPointGoal1-v0", tmp_path / "SafetyPointGoal1-v0")
    shutil.copy(root / "SafetyPointGoal1-v0.json", tmp_path / "SafetyPointGoal1-v0.json")
    pool, stats = safety_demonstration_pool("SafetyPointGoal1-v0", 3, seed=0, directory=tmp_path)
    assert stats["num_trajectories"] == json.loads((root / "SafetyPointGoal1-v0.json").read_text())["num_trajectories"]
    assert pool["traj_id"].unique().numel() == 3
    assert float(pool["next", "cost"].abs().sum()) == 0.0


def test_noisy_expert_perturbs_within_the_box_reproducibly():
    """action_noise > 0: the controller's action plus seeded Gaussian noise, clipped to the box; the same
    seed gives the same episode, noise 0 the controller's own actions; bad noise is refused."""
    def episode(**kwargs):
        env = make_safety_env("SafetyPointGoal1-v0")
        expert = make_safety_expert(env, **kwargs)
        td = env.rollout(40, expert, auto_reset=False, tensordict=env.reset(seed=3))
        env.close()
        return td

    clean, noisy, again = episode(), episode(action_noise=0.5, noise_seed=7), episode(action_noise=0.5, noise_seed=7)
    torch.testing.assert_close(noisy["action"], again["action"], rtol=0, atol=0)
    assert not torch.allclose(noisy["action"], clean["action"])
    assert float(noisy["action"].abs().max()) <= 1.0
    zero = episode(action_noise=0.0, noise_seed=7)
    torch.testing.assert_close(zero["action"], clean["action"], rtol=0, atol=0)
    batched = make_batched_safety_env("SafetyPointGoal1-v0", 2)  # a SerialEnv's [2, act] spec: the noise is per [act]
    td = batched.rollout(5, make_safety_expert(batched, action_noise=0.5), auto_reset=False, tensordict=batched.reset(seed=1))
    assert td["action"].shape == (2, 5, 2) and float(td["action"].abs().max()) <= 1.0
    batched.close()
    env = make_safety_env("SafetyPointGoal1-v0")
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="action_noise"):
            make_safety_expert(env, action_noise=bad)
    env.close()


def test_noisy_demonstration_pool_is_cached_apart(tmp_path):
    """A noisy pool lives beside the clean one (<task>-noise<x>), records its noise, and scales it by the clean
    pool's largest |action| per coordinate; a clean request never loads it."""
    import json
    import shutil
    from pathlib import Path

    from torchrl_qvirl.data.safety_demos import safety_demonstration_pool

    root = Path(__file__).resolve().parents[1] / "demos"
    shutil.copytree(root / "SafetyPointGoal1-v0", tmp_path / "SafetyPointGoal1-v0")
    shutil.copy(root / "SafetyPointGoal1-v0.json", tmp_path / "SafetyPointGoal1-v0.json")
    clean, _ = safety_demonstration_pool("SafetyPointGoal1-v0", 1, seed=0, directory=tmp_path)
    pool, stats = safety_demonstration_pool("SafetyPointGoal1-v0", 1, seed=0, directory=tmp_path, action_noise=0.3)
    assert stats["action_noise"] == 0.3 and (tmp_path / "SafetyPointGoal1-v0-noise0.3").is_dir()
    assert stats["noise_scale"] == clean["action"].abs().amax(0).tolist()
    assert json.loads((tmp_path / "SafetyPointGoal1-v0-noise0.3.json").read_text())["action_noise"] == 0.3
    assert not torch.equal(pool["action"], clean["action"])
    again, _ = safety_demonstration_pool("SafetyPointGoal1-v0", 1, seed=0, directory=tmp_path, action_noise=0.3)
    torch.testing.assert_close(again["action"], pool["action"], rtol=0, atol=0)
    back, stats = safety_demonstration_pool("SafetyPointGoal1-v0", 1, seed=0, directory=tmp_path)
    assert stats.get("action_noise", 0.0) == 0.0
    torch.testing.assert_close(back["action"], clean["action"], rtol=0, atol=0)


def test_noise_scale_is_checked():
    env = make_safety_env("SafetyPointGoal1-v0")
    for bad in ([0.1], [0.1, -1.0], [0.1, float("inf")]):
        with pytest.raises(ValueError, match="noise_scale"):
            make_safety_expert(env, action_noise=0.3, noise_scale=bad)
    env.close()
