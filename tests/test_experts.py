"""Classic-control env factory and the committed DQN experts (paper Sec. 4.1)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl.experts.classic import (
    UniformRandomPolicy,
    evaluate_policy,
    load_expert,
    make_expert_policy,
    save_expert,
)
from torchrl_qvirl.envs.classic_control import CLASSIC_CONTROL_ENVS, make_classic_env
from torchrl_qvirl.paper import CLASSIC_CONTROL_RETURNS

ROOT = Path(__file__).resolve().parents[1]
ENV_NAMES = ["CartPole-v1", "Acrobot-v1", "LunarLander-v2"]
# (env, episodes, minimum mean return): quick checks that the committed experts are experts.
# Thresholds sit well above what a random policy gets (CartPole ~21, Acrobot ~-500,
# LunarLander ~-176) and a little below each expert's 100-episode mean.
EXPERT_CHECKS = [("CartPole-v1", 5, 450.0), ("Acrobot-v1", 5, -110.0), ("LunarLander-v2", 5, 150.0)]


def test_supported_envs_table():
    assert set(CLASSIC_CONTROL_ENVS) == set(ENV_NAMES)
    assert CLASSIC_CONTROL_ENVS["CartPole-v1"].prior_scale == 1.0
    assert CLASSIC_CONTROL_ENVS["Acrobot-v1"].prior_scale == 1.0
    assert CLASSIC_CONTROL_ENVS["LunarLander-v2"].prior_scale == 5.0
    assert set(CLASSIC_CONTROL_RETURNS) == set(ENV_NAMES)
    for name, info in CLASSIC_CONTROL_ENVS.items():
        assert info["obs_dim"] == info.obs_dim
        assert CLASSIC_CONTROL_RETURNS[name]["expert_return"] > CLASSIC_CONTROL_RETURNS[name]["random_return"], name


@pytest.mark.parametrize("name", ENV_NAMES)
def test_env_specs(name):
    info = CLASSIC_CONTROL_ENVS[name]
    env = make_classic_env(name, seed=0)
    check_env_specs(env)
    assert env.action_spec.dtype == torch.int64
    assert env.action_spec.shape == torch.Size([])
    assert env.action_spec.space.n == info.num_actions
    assert env.observation_spec["observation"].shape == torch.Size([info.obs_dim])
    td = env.rollout(5)
    assert {"step_count", "episode_reward"} <= set(td["next"].keys())
    assert td["next", "step_count"][-1].item() == 5


def test_env_one_hot_and_batched():
    env = make_classic_env("CartPole-v1", categorical_action_encoding=False)
    assert env.action_spec.shape == torch.Size([2])
    benv = make_classic_env("Acrobot-v1", seed=3, num_envs=3)
    check_env_specs(benv)
    assert benv.batch_size == torch.Size([3])
    assert benv.action_spec.dtype == torch.int64


def test_batched_env_keeps_true_terminal_observation():
    """At a done step, ("next", "observation") is the terminal state, not zeros or the reset state.

    torchrl 0.15 + gymnasium 0.28 otherwise write zeros there (see ``_fix_terminal_obs_key``).
    """
    env = make_classic_env("CartPole-v1", seed=0, num_envs=4)
    td = env.rollout(80, break_when_any_done=False)  # random actions: many pole falls
    done = td["next", "done"].squeeze(-1)
    assert done.sum() >= 4
    final = td["next", "observation"][done]
    # CartPole terminates when |angle| > 12 deg (0.2095 rad) or |x| > 2.4
    assert ((final[:, 2].abs() > 0.2095) | (final[:, 0].abs() > 2.4)).all(), final
    # the step after a done starts from a fresh reset state (all entries in [-0.05, 0.05])
    # and elsewhere the next observation is the following root observation
    nxt, cur, d = td["next", "observation"][:, :-1], td["observation"][:, 1:], done[:, :-1]
    torch.testing.assert_close(nxt[~d], cur[~d])
    assert (cur[d].abs() <= 0.05).all()
    assert (td["step_count"][:, 1:][d] == 0).all()


@pytest.mark.parametrize("bad", ["CartPole-v0", "cartpole", "LunarLander-v3", "MountainCar-v0", ""])
def test_unknown_env_name_raises(bad):
    with pytest.raises(ValueError, match="Unsupported classic-control env"):
        make_classic_env(bad)
    with pytest.raises(ValueError, match="Unsupported classic-control env"):
        make_expert_policy(bad)
    with pytest.raises(ValueError, match="Unsupported classic-control env"):
        evaluate_policy(bad, None, 1)


def test_did_you_mean_hint():
    with pytest.raises(ValueError, match="did you mean 'LunarLander-v2'"):
        make_classic_env("LunarLander-v3")


@pytest.mark.parametrize("name", ENV_NAMES)
def test_policy_acts_on_env(name):
    env = make_classic_env(name, seed=0, num_envs=2)
    policy = make_expert_policy(name, num_cells=(32,))
    td = policy(env.reset())
    assert td["action"].dtype == torch.int64 and td["action"].shape == torch.Size([2])
    assert env.action_spec.is_in(td["action"])


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = make_expert_policy("LunarLander-v2", num_cells=(64, 64))
    path = save_expert(policy, tmp_path / "sub" / "x.pt", {"env_name": "LunarLander-v2", "num_cells": [64, 64],
                                                           "training_frames": 7, "mean_return": 1.5})
    loaded, meta = load_expert(path, return_metadata=True)
    assert meta["training_frames"] == 7 and meta["mean_return"] == 1.5 and meta["num_cells"] == [64, 64]
    env = make_classic_env("LunarLander-v2", seed=1, num_envs=4)
    td = env.rollout(20, policy, break_when_any_done=False)
    obs = td.select("observation").reshape(-1)
    a1 = policy(obs.clone())["action"]
    a2 = loaded(obs.clone())["action"]
    assert torch.equal(a1, a2)
    torch.testing.assert_close(policy(obs.clone())["action_value"], loaded(obs.clone())["action_value"],
                               rtol=0, atol=0)
    # a perturbed network does not round-trip to the same values: the check can fail
    with torch.no_grad():
        next(loaded.parameters()).add_(1.0)
    assert not torch.equal(policy(obs.clone())["action_value"], loaded(obs.clone())["action_value"])


def test_save_requires_env_name(tmp_path):
    with pytest.raises(ValueError, match="env_name"):
        save_expert(make_expert_policy("CartPole-v1"), tmp_path / "x.pt", {})


def test_load_rejects_foreign_file(tmp_path):
    torch.save({"a": torch.zeros(1)}, tmp_path / "y.pt")
    with pytest.raises(ValueError, match="not a torchrl_qvirl expert checkpoint"):
        load_expert(tmp_path / "y.pt")


def test_evaluate_policy_schema_and_reproducibility():
    policy = make_expert_policy("CartPole-v1", num_cells=(16,))
    out = evaluate_policy("CartPole-v1", policy, num_episodes=7, seed=5, num_envs=3)
    # the evaluation result schema of evaluate_episodes
    assert {"mean_reward", "sem_reward", "std_reward", "episode_reward", "episode_lengths", "num_episodes", "seed",
            "wall_s"} == set(out)
    assert out["num_episodes"] == 7 and len(out["episode_reward"]) == 7 and len(out["episode_lengths"]) == 7
    assert all(isinstance(r, float) for r in out["episode_reward"])
    assert math.isclose(out["mean_reward"], sum(out["episode_reward"]) / 7, rel_tol=1e-9)
    assert out["std_reward"] >= 0
    # CartPole gives +1 per step: the return equals the episode length
    assert out["episode_reward"] == [float(n) for n in out["episode_lengths"]]
    again = evaluate_policy("CartPole-v1", policy, num_episodes=7, seed=5, num_envs=3)
    assert {k: v for k, v in out.items() if k != "wall_s"} == {k: v for k, v in again.items() if k != "wall_s"}


def test_uniform_random_policy_is_seeded_and_poor():
    a = evaluate_policy("CartPole-v1", UniformRandomPolicy("CartPole-v1", seed=1), num_episodes=10, seed=0)
    b = evaluate_policy("CartPole-v1", UniformRandomPolicy("CartPole-v1", seed=1), num_episodes=10, seed=0)
    assert a["episode_reward"] == b["episode_reward"]
    assert a["mean_reward"] < 100  # random CartPole lasts ~22 steps


@pytest.mark.parametrize("name,episodes,threshold", EXPERT_CHECKS)
def test_committed_expert(name, episodes, threshold):
    path = ROOT / "experts" / f"{name}.pt"
    assert path.exists(), f"missing checkpoint {path}: run recipes/train_expert.py env.name={name}"
    assert path.stat().st_size < 400_000
    policy, meta = load_expert(path, return_metadata=True)
    assert meta["env_name"] == name
    assert meta["eval_episodes"] == 100 and meta["training_frames"] > 0
    assert math.isclose(meta["mean_return"], CLASSIC_CONTROL_RETURNS[name]["expert_return"], abs_tol=0.5)
    out = evaluate_policy(name, policy, num_episodes=episodes, seed=123)
    assert out["mean_reward"] >= threshold, (name, out["episode_reward"])


def test_training_curve_counts_training_processes_and_writes_a_png(tmp_path):
    from torchrl_qvirl.record import count_training_processes, plot_training_curve

    history = [{"frames": 10, "mean": 1.0, "wall_s": 5.0}, {"frames": 20, "mean": 3.0, "wall_s": 9.0},
               {"frames": 30, "mean": 2.0, "wall_s": 2.0}, {"frames": 40, "mean": 4.0, "wall_s": 1.0}]
    assert (count_training_processes(history) == 3 and count_training_processes(history[:2]) == 1
            and count_training_processes([]) == 0)
    path = plot_training_curve(history, tmp_path / "c.png", "SAC Hopper-v4", selected_at=40, final=(4.0, 0.5))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no periodic evaluations"):
        plot_training_curve([], tmp_path / "d.png", "x")
