"""Evaluation of a policy over seeded test episodes: per-episode sums of reward (J_R) and cost (J_C)."""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import torch
from torchrl.envs import EnvBase, SerialEnv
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
    num_envs: int = 1,
) -> dict:
    """Run ``num_episodes`` greedy episodes (episode i reset with seed ``seed + i``), each cut at
    ``max_steps``.

    ``num_envs > 1`` runs them in chunks of ``num_envs`` in a TorchRL ``SerialEnv`` of ``make_env``
    copies (sub-env j of the chunk starting at episode c seeded with ``seed + c + j``), so the
    policy scores a ``[num_envs]`` batch per step; the episodes and their seeds are the same as
    with ``num_envs=1``.

    Returns, for each key k of ``sum_keys`` (read at ``("next", k)``): ``episode_<k>`` (list),
    ``mean_<k>`` and ``sem_<k>`` (standard error), plus ``episode_lengths`` and ``wall_s``.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    sums = {k: [] for k in sum_keys}
    lengths = []
    start = time.perf_counter()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        if num_envs == 1:
            env = make_env()
            for i in tqdm(range(num_episodes), desc=desc, disable=not progress):
                env.set_seed(seed + i)
                if hasattr(policy, "reset"):
                    policy.reset()
                rollout = env.rollout(max_steps, policy, break_when_any_done=True)
                for k in sum_keys:
                    sums[k].append(float(rollout["next", k].sum()))
                lengths.append(rollout.shape[0])
            env.close()
        else:
            bar = tqdm(total=num_episodes, desc=desc, disable=not progress)
            for first in range(0, num_episodes, num_envs):
                n = min(num_envs, num_episodes - first)
                chunk_sums, chunk_lengths = _first_episodes(make_env, policy, n, seed + first, max_steps, sum_keys)
                for k in sum_keys:
                    sums[k] += chunk_sums[k]
                lengths += chunk_lengths
                bar.update(n)
            bar.close()
    out = {"num_episodes": num_episodes, "seed": seed, "episode_lengths": lengths,
           "wall_s": time.perf_counter() - start}
    for k, values in sums.items():
        mean, sem = mean_and_sem(values)
        out |= {f"episode_{k}": values, f"mean_{k}": mean, f"sem_{k}": sem}
    return out


def _first_episodes(make_env, policy, n: int, seed: int, max_steps: int, sum_keys) -> tuple[dict, list[int]]:
    """The first episode (cut at ``max_steps``) of each of ``n`` seeded sub-envs of a ``SerialEnv``:
    per-episode sums of ``("next", k)`` and lengths."""
    env = SerialEnv(n, make_env)
    env.start()
    for j, sub in enumerate(env._envs):  # the same per-episode seeds as the sequential loop
        sub.set_seed(seed + j)
    if hasattr(policy, "reset"):
        policy.reset()
    td = env.reset()
    finished = torch.zeros(n, dtype=torch.bool)
    totals = {k: torch.zeros(n, dtype=torch.float64) for k in sum_keys}
    lengths = torch.zeros(n, dtype=torch.long)
    for _ in range(max_steps):
        td, td_next = env.step_and_maybe_reset(policy(td))
        running = ~finished
        for k in sum_keys:
            totals[k] += torch.where(running, td["next", k].reshape(n, -1).sum(-1).double(), 0.0)
        lengths += running.long()
        finished |= td["next", "done"].reshape(n)
        if finished.all():
            break
        td = td_next
    env.close()
    return {k: v.tolist() for k, v in totals.items()}, lengths.tolist()
