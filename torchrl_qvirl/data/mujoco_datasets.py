"""D4RL-style offline datasets made here (D4RL cannot be downloaded), following its definitions (Fu et
al. 2021): ``medium`` = rollouts of a policy at about a third of the expert's return, ``medium-replay`` =
the replay buffer of the expert's training up to that policy, ``medium-expert`` = medium and expert
rollouts, 50/50. Each is a demonstration pool (``save_demonstrations``)."""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from torchrl_qvirl.data.rollouts import collect_transitions

__all__ = ["D4RL_DATASETS", "d4rl_style_datasets", "concat_pools"]

D4RL_DATASETS = ("medium", "medium-replay", "medium-expert")


def concat_pools(*pools: TensorDictBase) -> TensorDictBase:
    """Pools one after the other, each one's ``traj_id`` shifted past the previous ones'."""
    out, offset = [], 0
    for pool in pools:
        pool = pool.clone()
        ids = pool["traj_id"] - pool["traj_id"].min() + offset
        pool.set("traj_id", ids)
        offset = int(ids.max()) + 1
        out.append(pool)
    return torch.cat(out, 0)


def d4rl_style_datasets(
    make_env: Callable[[], EnvBase],
    expert,
    medium,
    medium_replay: TensorDictBase | None,
    num_steps: int,
    *,
    seed: int = 0,
    max_steps: int = 1000,
    progress: bool = True,
    kinds: tuple[str, ...] = D4RL_DATASETS,
) -> tuple[dict[str, TensorDictBase], dict]:
    """The datasets ``kinds`` (default all three): ``medium`` (``medium`` policy, random mode, whole
    episodes up to ``num_steps`` transitions), ``medium-replay`` (the given pool), ``medium-expert`` (the
    medium rollouts plus as many of the ``expert``'s; the expert is rolled out only for it).
    ``medium_replay=None`` (the SAC replay up to the snapshot is gone: it cannot be regenerated) leaves
    medium-replay out of ``pools``. Returns ``(pools, stats)``."""
    unknown = sorted(set(kinds) - set(D4RL_DATASETS))
    if unknown or not kinds:
        raise ValueError(f"kinds must be a non-empty subset of {D4RL_DATASETS}, got {list(kinds)}")
    pools, med_stats, exp_stats = {}, None, None
    if "medium" in kinds or "medium-expert" in kinds:
        med, med_stats = collect_transitions(make_env, medium, num_steps, seed=seed, max_steps=max_steps, progress=progress)
        if "medium" in kinds:
            pools["medium"] = med
    if "medium-expert" in kinds:
        exp, exp_stats = collect_transitions(make_env, expert, num_steps, seed=seed + 10_000_000, max_steps=max_steps,
                                             progress=progress)
        pools["medium-expert"] = concat_pools(med, exp)
    if medium_replay is not None and "medium-replay" in kinds:
        pools["medium-replay"] = medium_replay
    replay_stats = {"transitions": medium_replay.batch_size[0]} if medium_replay is not None else {"missing": True}
    stats = {"medium": med_stats, "expert_half": exp_stats, "medium-replay": replay_stats,
             **{f"{k}_transitions": v.batch_size[0] for k, v in pools.items()}}
    return pools, stats
