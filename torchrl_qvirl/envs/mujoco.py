"""MuJoCo locomotion envs of the paper's Sec. 4.2 (Table 1) as TorchRL envs."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, RewardSum, StepCounter, TransformedEnv

__all__ = ["MUJOCO_ENVS", "MujocoSpec", "check_mujoco_env_name", "make_mujoco_env"]


@dataclass(frozen=True)
class MujocoSpec:
    """Static facts about one MuJoCo task: sizes, episode limit, D4RL's reference returns (for the
    normalised score 100 · (return − random) / (expert − random)), the expert's target return and the
    medium policy's (a third of the target, D4RL's definition)."""

    obs_dim: int
    action_dim: int
    max_episode_steps: int
    d4rl_random_return: float
    d4rl_expert_return: float
    target_return: float   # the expert aimed at (SAC's usual return at ~1M steps)
    medium_return: float   # a third of it: where the "medium" policy of D4RL's definitions is taken


MUJOCO_ENVS: dict[str, MujocoSpec] = {
    "Hopper-v4": MujocoSpec(11, 3, 1000, -20.272305, 3234.3, 3000.0, 1000.0),
    "HalfCheetah-v4": MujocoSpec(17, 6, 1000, -280.178953, 12135.0, 8000.0, 2700.0),
    "Walker2d-v4": MujocoSpec(17, 6, 1000, 1.629008, 4592.3, 3500.0, 1200.0),
}


def check_mujoco_env_name(name: str) -> MujocoSpec:
    """The :class:`MujocoSpec` of ``name``, or a ``ValueError`` listing the supported tasks."""
    if name not in MUJOCO_ENVS:
        raise ValueError(f"unknown MuJoCo task {name!r}; supported: {sorted(MUJOCO_ENVS)}")
    return MUJOCO_ENVS[name]


def make_mujoco_env(name: str, *, seed: int | None = None, device: str | torch.device = "cpu") -> EnvBase:
    """``GymEnv(name)`` (gymnasium 0.28.1, mujoco 2.3.3) with ``DoubleToFloat`` (float64 → float32
    observations), ``StepCounter`` and ``RewardSum`` (``"episode_reward"``); seeded when ``seed`` is given."""
    check_mujoco_env_name(name)
    env = TransformedEnv(GymEnv(name, device=device))
    env.append_transform(DoubleToFloat())
    env.append_transform(StepCounter())
    env.append_transform(RewardSum())
    if seed is not None:
        env.set_seed(int(seed))
    return env
