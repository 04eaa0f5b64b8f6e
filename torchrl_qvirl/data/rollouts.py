"""Roll a policy out into a demonstration pool (the layout of :mod:`torchrl_qvirl.data.demonstrations`)."""
from __future__ import annotations

import itertools
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from torchrl_qvirl.data.demonstrations import REQUIRED_KEYS, concat_rollouts
from torchrl_qvirl.record.evaluate import seeded_episodes

__all__ = ["collect_demonstrations", "collect_transitions"]


@torch.no_grad()
def collect_demonstrations(
    make_env: Callable[[], EnvBase],
    policy,
    num_trajectories: int,
    *,
    seed: int = 0,
    max_steps: int = 1000,
    keep: Callable[[TensorDictBase], bool] | None = None,
    extra_keys: tuple = (),
    max_attempts: int | None = None,
    progress: bool = True,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
) -> tuple[TensorDictBase, dict]:
    """Roll ``policy`` out for ``num_trajectories`` kept episodes, acting under ``exploration_type``
    (default greedy; ``RANDOM``: a stochastic policy's samples, as D4RL's expert datasets).

    Episode i is reset with seed ``seed + i``. ``keep(rollout)`` filters episodes (e.g. zero safety
    cost); at most ``max_attempts`` episodes are tried (default 4× the target). Only the keys of
    :data:`REQUIRED_KEYS` (plus ``extra_keys``) are stored.

    Returns ``(pool [N], stats)`` with per-episode returns of the kept and tried episodes.

    Examples:
        >>> from functools import partial
        >>> from torchrl_qvirl.data import collect_demonstrations
        >>> from torchrl_qvirl.envs import make_classic_env
        >>> from torchrl_qvirl.experts import UniformRandomPolicy
        >>> pool, stats = collect_demonstrations(partial(make_classic_env, "CartPole-v1"), UniformRandomPolicy("CartPole-v1"),
        ...                                      num_trajectories=2, seed=0, progress=False)
        >>> pool["traj_id"].unique().tolist(), bool(pool["next", "done"][-1])
        ([0, 1], True)
        >>> stats["num_trajectories"], stats["episodes_tried"], stats["mean_return"] == pool.batch_size[0] / 2
        (2, 2, True)
    """
    env = make_env()
    attempts = max_attempts or 4 * num_trajectories
    kept, returns, tried_returns = [], [], []
    keys = [k for k in REQUIRED_KEYS if k not in ("traj_id", "step")] + list(extra_keys)
    bar = tqdm(total=num_trajectories, desc="demonstrations", disable=not progress)
    # stateful (e.g. scripted) experts are reset before each episode by seeded_episodes
    for rollout in seeded_episodes(env, policy, range(seed, seed + attempts), max_steps, exploration_type=exploration_type):
        ret = float(rollout["next", "reward"].sum())
        tried_returns.append(ret)
        if keep is None or keep(rollout):
            kept.append(rollout.select(*keys))
            returns.append(ret)
            bar.update(1)
        if len(kept) == num_trajectories:
            break
    bar.close()
    env.close()
    if len(kept) < num_trajectories:
        raise RuntimeError(f"only {len(kept)} of {num_trajectories} episodes passed the filter in {attempts} tries")
    stats = {
        "num_trajectories": len(kept),
        "episodes_tried": len(tried_returns),
        "fraction_kept": len(kept) / len(tried_returns),
        "mean_return": float(torch.tensor(returns).mean()),
        "std_return": float(torch.tensor(returns).std(unbiased=False)),
        "mean_return_tried": float(torch.tensor(tried_returns).mean()),
    }
    return concat_rollouts(kept), stats


@torch.no_grad()
def collect_transitions(
    make_env: Callable[[], EnvBase],
    policy,
    num_steps: int,
    *,
    seed: int = 0,
    max_steps: int = 1000,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    progress: bool = True,
) -> tuple[TensorDictBase, dict]:
    """Whole episodes of ``policy`` (acting under ``exploration_type``: by default its random mode, as
    D4RL's datasets were rolled out) until at least ``num_steps`` transitions: a pool ``[N ≥ num_steps]``
    and ``{"episodes", "transitions", "mean_return"}``. Episode i is seeded ``seed + i``."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    env = make_env()
    keys = [k for k in REQUIRED_KEYS if k not in ("traj_id", "step")]
    kept, returns, total = [], [], 0
    bar = tqdm(total=num_steps, desc="transitions", disable=not progress)
    for rollout in seeded_episodes(env, policy, itertools.count(seed), max_steps, exploration_type=exploration_type):
        kept.append(rollout.select(*keys))
        returns.append(float(rollout["next", "reward"].sum()))
        total += rollout.shape[0]
        bar.update(rollout.shape[0])
        if total >= num_steps:
            break
    bar.close()
    env.close()
    return concat_rollouts(kept), {"episodes": len(kept), "transitions": total,
                                   "mean_return": float(torch.tensor(returns).mean())}
