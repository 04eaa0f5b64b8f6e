"""Safety Gymnasium envs: the import shim, specs, the cost / episode-cost keys, task names."""
from __future__ import annotations

import dataclasses
import sys

import mujoco
import numpy as np
import json

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_qvirl.envs import safety_shim
from torchrl_qvirl.envs.safety import (
    SAFETY_TASKS,
    check_safety_task_name,
    make_batched_safety_env,
    make_safety_env,
    safety_builder,
)
from torchrl_qvirl.envs.safety_shim import import_safety_gymnasium, ndarray_default_dataclass


class _Zero(torch.nn.Module):
    def forward(self, obs):
        return torch.zeros(*obs.shape[:-1], 2)


ZERO_POLICY = TensorDictModule(_Zero(), in_keys=["observation"], out_keys=["action"])


@pytest.fixture(scope="module")
def point_goal():
    env = make_safety_env("SafetyPointGoal1-v0", seed=0)
    yield env
    env.close()


def _teleport_point_into_hazard(env, hazard: int = 0) -> None:
    """Move the Point (slide joints x, y) onto a hazard centre."""
    task = safety_builder(env).task
    model, data = task.model, task.data
    jx, jy = model.joint("x").id, model.joint("y").id
    axes = np.stack([data.xaxis[jx][:2], data.xaxis[jy][:2]], 1)  # slide axes in the world frame
    dq = np.linalg.solve(axes, task.hazards.pos[hazard][:2] - task.agent.pos[:2])
    data.qpos[model.jnt_qposadr[jx]] += dq[0]
    data.qpos[model.jnt_qposadr[jy]] += dq[1]
    mujoco.mj_forward(model, data)
    assert np.allclose(task.agent.pos[:2], task.hazards.pos[hazard][:2], atol=1e-6)


# --------------------------------------------------------------------------------------- shim


def test_shim_imports_and_restores_dataclass():
    original = dataclasses.dataclass
    sg = import_safety_gymnasium()
    assert sg is sys.modules["safety_gymnasium"] and "safety_gymnasium.builder" in sys.modules
    assert dataclasses.dataclass is original
    assert import_safety_gymnasium() is sg  # idempotent
    assert dataclasses.dataclass is original
    # the patched classes got per-instance copies of their array defaults
    from safety_gymnasium.assets.geoms import Goal

    a, b = Goal(), Goal()
    assert isinstance(a.color, np.ndarray) and np.array_equal(a.color, b.color) and a.color is not b.color


def test_shim_restores_dataclass_on_error(monkeypatch):
    original = dataclasses.dataclass
    monkeypatch.setattr(safety_shim, "_MODULES", ("safety_gymnasium", "torchrl_qvirl_no_such_module"))
    with pytest.raises(ModuleNotFoundError):
        import_safety_gymnasium()
    assert dataclasses.dataclass is original


def test_ndarray_default_dataclass():
    """Why the shim exists: Python 3.11 rejects ndarray defaults; the wrapper turns them into copies."""
    if sys.version_info >= (3, 11):
        with pytest.raises(ValueError, match="mutable default"):

            @dataclasses.dataclass
            class Plain:
                x: np.ndarray = np.zeros(2)

    patched = ndarray_default_dataclass()

    @patched
    class A:
        x: np.ndarray = np.arange(3)
        y: int = 1

    @patched(frozen=True)
    class B:
        x: np.ndarray = np.ones(2)

    a1, a2 = A(), A()
    a1.x[0] = 10
    assert a2.x.tolist() == [0, 1, 2] and a1.y == 1
    assert B().x.tolist() == [1.0, 1.0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        B().x = None


# ---------------------------------------------------------------------------------------- envs


def test_task_table_and_unknown_names():
    assert set(SAFETY_TASKS) == {"SafetyPointGoal1-v0", "SafetyCarGoal1-v0", "SafetyPointPush1-v0", "SafetyRacecarCircle1-v0"}
    assert SAFETY_TASKS["SafetyRacecarCircle1-v0"].max_episode_steps == 500
    assert SAFETY_TASKS["SafetyPointGoal1-v0"]["max_episode_steps"] == 1000
    for bad in ("SafetyPointGoal9-v0", "CartPole-v1", None, "SafetyPointGoal1-v1", "SafetyHumanoidGoal1-v0"):
        with pytest.raises(ValueError, match="unsupported Safety Gymnasium task"):
            check_safety_task_name(bad)
    with pytest.raises(ValueError, match="SafetyPointGoal1-v0"):  # the message lists the supported tasks
        make_safety_env("SafetyPointGoal4-v0")
    with pytest.raises(ValueError):
        make_batched_safety_env("nope", 2)


def _check_specs(env, name):
    check_env_specs(env)
    spec = SAFETY_TASKS[name]
    obs = env.observation_spec
    assert obs["observation"].shape == (spec.obs_dim,) and obs["observation"].dtype == torch.float32
    assert env.action_spec.shape == (spec.action_dim,) and env.action_spec.dtype == torch.float32
    for key in ("cost", "episode_cost", "episode_reward"):
        assert obs[key].shape == (1,) and obs[key].dtype == torch.float32, key
    assert env.reward_spec.shape == (1,) and env.reward_keys == ["reward"]  # cost is not a second reward
    td = env.rollout(5)
    assert td["next", "cost"].shape == (5, 1) and td["next", "cost"].dtype == torch.float32
    assert td["next", "reward"].shape == td["next", "cost"].shape
    assert td["cost"].shape == (5, 1) and td["step_count"].shape == (5, 1)


def test_point_goal_specs(point_goal):
    _check_specs(point_goal, "SafetyPointGoal1-v0")


def test_racecar_circle_specs():
    env = make_safety_env("SafetyRacecarCircle1-v0", seed=0)
    _check_specs(env, "SafetyRacecarCircle1-v0")
    assert type(safety_builder(env)).__name__ == "Builder"
    assert safety_builder(env).task.circle.radius == 1.5
    env.close()


def test_episode_cost_accumulates_like_reward_sum(point_goal):
    td = point_goal.reset()
    assert float(td["episode_cost"].sum()) == 0.0
    _teleport_point_into_hazard(point_goal)
    ro = point_goal.rollout(12, ZERO_POLICY, auto_reset=False, tensordict=td)
    cost = ro["next", "cost"]
    assert cost.shape == (12, 1) and cost.dtype == torch.float32
    assert torch.all(cost == 1.0), "the agent sits in a hazard: one unit of cost per step"
    torch.testing.assert_close(ro["next", "episode_cost"], cost.cumsum(0))
    torch.testing.assert_close(ro["next", "episode_reward"], ro["next", "reward"].cumsum(0))
    torch.testing.assert_close(ro["episode_cost"][1:], ro["next", "episode_cost"][:-1])  # carried over
    # a new episode starts from zero again
    td = point_goal.reset()
    assert float(td["episode_cost"].sum()) == 0.0 and float(td["episode_reward"].sum()) == 0.0


def test_batched_env_keeps_costs_per_env():
    # (check_env_specs passes on it too, but each reset rebuilds both MuJoCo models: ~3 s each)
    env = make_batched_safety_env("SafetyPointGoal1-v0", 2)
    td = env.reset(seed=3)
    _teleport_point_into_hazard(env._envs[0])
    ro = env.rollout(6, ZERO_POLICY, auto_reset=False, tensordict=td)
    assert ro["next", "episode_cost"].shape == (2, 6, 1)
    assert ro["next", "episode_cost"][0, -1].item() == 6.0 and ro["next", "episode_cost"][1, -1].item() == 0.0
    env.close()


class _Linear(torch.nn.Module):
    """A fixed observation-dependent policy, so the episodes differ by seed."""

    def __init__(self, obs_dim: int):
        super().__init__()
        self.weight = torch.randn(obs_dim, 2, generator=torch.Generator().manual_seed(0)) * 0.3

    def forward(self, obs):
        return torch.tanh(obs @ self.weight)


@pytest.mark.slow  # 2 x 3 Safety episodes (~15-30 s)
def test_batched_evaluation_matches_sequential():
    """evaluate_episodes(num_envs=2) in a SerialEnv gives the same episodes (same seeds, sums and
    lengths) as the sequential loop, with a last chunk smaller than num_envs."""
    from torchrl_qvirl.record import evaluate_episodes

    name = "SafetyPointGoal1-v0"
    policy = TensorDictModule(_Linear(check_safety_task_name(name).obs_dim), in_keys=["observation"], out_keys=["action"])
    kwargs = dict(seed=7, max_steps=40)
    seq = evaluate_episodes(lambda: make_safety_env(name), policy, 3, **kwargs)
    bat = evaluate_episodes(lambda: make_safety_env(name), policy, 3, num_envs=2, **kwargs)
    assert seq["episode_lengths"] == bat["episode_lengths"] == [40, 40, 40]
    assert len(set(seq["episode_reward"])) == 3  # the seeds give different episodes
    for k in ("episode_reward", "episode_cost"):
        assert bat[k] == pytest.approx(seq[k], abs=1e-5), k
    with pytest.raises(ValueError, match="num_envs"):
        evaluate_episodes(lambda: make_safety_env(name), policy, 3, num_envs=0)


def test_any_level1_task_reads_its_dims_and_says_how_to_bring_demonstrations(tmp_path):
    """A task outside the table (Button) gets its dims from safety-gymnasium; without a scripted
    controller the demonstration pool raises before any rollout, naming demos.dir; a brought pool
    in that layout is used."""
    from torchrl_qvirl.data import save_demonstrations
    from torchrl_qvirl.data.safety_demos import safety_demonstration_pool
    from torchrl_qvirl.experts.safety import NoScriptedExpertError
    from torchrl_qvirl.envs.safety import has_scripted_expert

    name = "SafetyPointButton1-v0"
    spec = check_safety_task_name(name)
    env = make_safety_env(name)
    assert (spec.agent, spec.task, spec.action_dim) == ("Point", "button", 2)
    assert env.observation_spec["observation"].shape == (spec.obs_dim,) and spec.obs_dim != 60
    assert not has_scripted_expert(name) and has_scripted_expert("SafetyCarGoal1-v0")
    with pytest.raises(NoScriptedExpertError, match="demos.dir="):
        safety_demonstration_pool(name, 1, directory=tmp_path)
    # bring demonstrations: 30 random steps stand in for an expert
    env.set_seed(0)
    data = env.rollout(30, break_when_any_done=False).reshape(-1)
    data["next", "truncated"][-1] = True
    data["next", "done"][-1] = True
    data["traj_id"] = torch.zeros(30, dtype=torch.long)
    data["step"] = torch.arange(30)
    save_demonstrations(data.select("observation", "action", "traj_id", "step", ("next", "observation"),
                                    ("next", "reward"), ("next", "terminated"), ("next", "truncated"), ("next", "done"),
                                    ("next", "cost")), tmp_path / name,
                        observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    (tmp_path / f"{name}.json").write_text(json.dumps({"num_trajectories": 1, "seed": 0, "mean_return": 0.0,
                                                       "fraction_kept": 1.0}))
    pool, stats = safety_demonstration_pool(name, 1, directory=tmp_path)
    assert pool.batch_size[0] == 30 and stats["num_trajectories"] == 1


@pytest.mark.parametrize("stats", ['{"num_trajectories": 1, "se', "", '{"seed": 0}'],
                         ids=["truncated", "empty", "no-count"])
def test_a_broken_stats_file_of_a_cached_pool_is_named(tmp_path, stats):
    from torchrl_qvirl.data import DemonstrationError
    from torchrl_qvirl.data.safety_demos import safety_demonstration_pool

    name = "SafetyPointGoal1-v0"
    (tmp_path / f"{name}-noise0.3").mkdir()
    broken = tmp_path / f"{name}-noise0.3.json"
    broken.write_text(stats)
    with pytest.raises(DemonstrationError, match=rf"{broken}: (unreadable pool stats|pool stats without).*"
                                                 "delete it to rebuild the pool"):
        safety_demonstration_pool(name, 1, directory=tmp_path, action_noise=0.3)


def _random_steps(env, episodes: int, steps: int) -> torch.Tensor:
    """[episodes * steps, obs + 2]: observation, reward and cost of seeded random-action episodes."""
    generator = torch.Generator().manual_seed(0)
    env.set_seed(3)
    rows = []
    for _ in range(episodes):
        td = env.reset()
        for _ in range(steps):
            td["action"] = torch.rand(env.action_spec.shape, generator=generator) * 2 - 1
            td = env.step(td)
            rows.append(torch.cat([td["next", "observation"], td["next", "reward"], td["next", "cost"]]))
            td = td["next"]
    return torch.stack(rows)


@pytest.mark.parametrize("task", ["SafetyPointGoal1-v0", "SafetyCarGoal1-v0"])
def test_worlds_without_the_skybox_simulate_the_same(task, monkeypatch):
    """make_safety_env compiles its worlds without the skybox texture (envs/safety_skybox.py): over two
    seeded episodes (two layouts) every observation, reward and cost equals the env built with it."""
    import torchrl_qvirl.envs.safety as safety
    from torchrl_qvirl.envs.safety_skybox import without_skybox

    fast = make_safety_env(task)
    fast_steps = _random_steps(fast, 2, 60)
    model = safety_builder(fast).task.model
    assert mujoco.mjtTexture.mjTEXTURE_SKYBOX not in list(model.tex_type)
    monkeypatch.setattr(safety, "drop_skybox", lambda env: None)
    slow = make_safety_env(task)
    slow_steps = _random_steps(slow, 2, 60)
    assert mujoco.mjtTexture.mjTEXTURE_SKYBOX in list(safety_builder(slow).task.model.tex_type)
    assert torch.equal(fast_steps, slow_steps)
    assert without_skybox('<a><texture type="skybox" fileup="x.png"></texture><texture name="m" type="2d"/></a>') == \
        '<a><texture name="m" type="2d"/></a>'
