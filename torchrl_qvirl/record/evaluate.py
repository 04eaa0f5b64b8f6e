"""Evaluation of a policy over seeded test episodes: per-episode sums of reward (J_R) and cost (J_C)."""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_qvirl.record.stats import mean_and_sem

__all__ = ["evaluate_episodes"]


@torch.no_grad()
def evaluate_episodes(
    make_env: Callable[[], EnvBase],
    policy,
    num_episodes: int,
    *,
    seed: int = 0,
    max_steps: int = 1000,
    sum_keys: Sequence[str] = ("reward", "cost"),
    progress: bool = False,
    desc: str = "evaluation",
) -> dict:
    """Run ``num_episodes`` greedy episodes (episode i reset with seed ``seed + i``).

    Returns, for each key k of ``sum_keys`` (read at ``("next", k)``): ``episode_<k>`` (list),
    ``mean_<k>`` and ``sem_<k>`` (standard error), plus ``episode_lengths`` and ``wall_s``.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    env = make_env()
    sums = {k: [] for k in sum_keys}
    lengths = []
    start = time.perf_counter()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in tqdm(range(num_episodes), desc=desc, disable=not progress):
            env.set_seed(seed + i)
            if hasattr(policy, "reset"):
                policy.reset()
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            for k in sum_keys:
                sums[k].append(float(rollout["next", k].sum()))
            lengths.append(rollout.shape[0])
    env.close()
    out = {"num_episodes": num_episodes, "seed": seed, "episode_lengths": lengths,
           "wall_s": time.perf_counter() - start}
    for k, values in sums.items():
        mean, sem = mean_and_sem(values)
        out |= {f"episode_{k}": values, f"mean_{k}": mean, f"sem_{k}": sem}
    return out
