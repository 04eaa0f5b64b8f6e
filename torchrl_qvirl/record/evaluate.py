"""The one evaluation helper: seeded episodes of a policy under ``set_exploration_type(DETERMINISTIC)``.

Two loops serve every caller: :func:`seeded_episodes` (one env, one ``env.rollout`` per seed:
``evaluate_episodes(num_envs=1)``, the scripted Safety experts, demonstration collection) and
:func:`first_episodes` (the first episode of each sub-env of a batched env, stepped together:
``evaluate_episodes(num_envs>1)`` over a ``SerialEnv``, the classic-control ``evaluate_policy`` over
gymnasium's vector env). :func:`evaluate_episodes` reports per-episode sums of reward (J_R) and cost (J_C);
:func:`evaluate_methods` runs it for several policies, split into chunks of episodes over worker processes.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_qvirl.record.stats import mean_and_sem

__all__ = ["episode_summary", "evaluate_episodes", "evaluate_methods", "first_episodes", "seeded_episodes"]


def seeded_episodes(env: EnvBase, policy, seeds, max_steps: int, *, reset_with_seed: bool = False,
                    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC):
    """Yield one ``env.rollout`` (cut at ``max_steps`` or the first done) per seed of ``seeds``, the
    policy (``reset()`` first when it has one, e.g. a stateful scripted expert) acting under
    ``exploration_type``. The env is seeded with ``env.set_seed(seed)`` (then reset by the rollout),
    or with one ``env.reset(seed=seed)`` when ``reset_with_seed`` (for envs whose reset is costly)."""
    for seed in seeds:
        with torch.no_grad(), set_exploration_type(exploration_type):
            if hasattr(policy, "reset"):
                policy.reset()
            if reset_with_seed:
                td0 = env.reset(seed=seed)
                rollout = env.rollout(max_steps, policy, break_when_any_done=True, auto_reset=False, tensordict=td0)
            else:
                env.set_seed(seed)
                rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        yield rollout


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
    postproc: Callable | None = None,
) -> dict:
    """Run ``num_episodes`` greedy episodes (episode i reset with seed ``seed + i``), each cut at
    ``max_steps``.

    ``postproc`` rewrites each episode's transitions before they are summed, as a collector's ``postproc``
    does a batch (``num_envs > 1``: each step's ``[num_envs]`` transitions), e.g. a
    :class:`~torchrl_qvirl.envs.QVIRLReward` with ``out_key="learned_reward"``: the learned reward of a whole
    episode in one call, the same values as that transform in the env one step at a time, at a fraction of
    the cost.

    ``num_envs > 1`` runs them in chunks of ``num_envs`` in a TorchRL ``SerialEnv`` of ``make_env``
    copies (sub-env j of the chunk starting at episode c seeded with ``seed + c + j``), so the
    policy scores a ``[num_envs]`` batch per step; the episodes and their seeds are the same as
    with ``num_envs=1``.

    Returns (:func:`episode_summary`), for each key k of ``sum_keys`` (read at ``("next", k)``):
    ``episode_<k>`` (list), ``mean_<k>``, ``sem_<k>`` (standard error) and ``std_<k>`` (population std),
    plus ``episode_lengths``, ``num_episodes``, ``seed`` and ``wall_s``.

    Examples:
        >>> from functools import partial
        >>> from torchrl_qvirl.envs import make_classic_env
        >>> from torchrl_qvirl.experts import UniformRandomPolicy
        >>> from torchrl_qvirl.record import evaluate_episodes
        >>> make_env = partial(make_classic_env, "CartPole-v1")
        >>> out = evaluate_episodes(make_env, UniformRandomPolicy("CartPole-v1", seed=0), 3, seed=0, sum_keys=("reward",))
        >>> len(out["episode_reward"]), out["episode_reward"] == [float(n) for n in out["episode_lengths"]]
        (3, True)
        >>> out["mean_reward"] == sum(out["episode_reward"]) / 3
        True
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    sums = {k: [] for k in sum_keys}
    lengths = []
    start = time.perf_counter()
    if num_envs == 1:
        env = make_env()
        episodes = seeded_episodes(env, policy, range(seed, seed + num_episodes), max_steps)
        for rollout in tqdm(episodes, desc=desc, disable=not progress, total=num_episodes):
            if postproc is not None:
                rollout = postproc(rollout)
            for k in sum_keys:
                sums[k].append(float(rollout["next", k].sum()))
            lengths.append(rollout.shape[0])
        env.close()
    else:
        bar = tqdm(total=num_episodes, desc=desc, disable=not progress)
        for first in range(0, num_episodes, num_envs):
            n = min(num_envs, num_episodes - first)
            env = SerialEnv(n, make_env)
            env.start()
            for j, sub in enumerate(env._envs):  # the same per-episode seeds as the sequential loop
                sub.set_seed(seed + first + j)
            chunk_sums, chunk_lengths = first_episodes(env, policy, n, max_steps, sum_keys=sum_keys, postproc=postproc)
            env.close()
            for k in sum_keys:
                sums[k] += chunk_sums[k]
            lengths += chunk_lengths
            bar.update(n)
        bar.close()
    return episode_summary(num_episodes, seed, sums, lengths, time.perf_counter() - start)


def episode_summary(num_episodes: int, seed: int, sums: dict, lengths: list, wall_s: float) -> dict:
    """The evaluation result schema, shared by :func:`evaluate_episodes` and
    :func:`~torchrl_qvirl.experts.evaluate_policy`: ``num_episodes``, ``seed``, ``episode_lengths`` and
    ``wall_s``, and for each key k of ``sums`` (k → per-episode values) ``episode_<k>``, ``mean_<k>``,
    ``sem_<k>`` (standard error) and ``std_<k>`` (population standard deviation)."""
    out = {"num_episodes": num_episodes, "seed": seed, "episode_lengths": lengths, "wall_s": wall_s}
    for k, values in sums.items():
        mean, sem = mean_and_sem(values)
        std = float(np.asarray(values, dtype=np.float64).std())
        out |= {f"episode_{k}": values, f"mean_{k}": mean, f"sem_{k}": sem, f"std_{k}": std}
    return out


def _episode_chunks(num_episodes: int, parts: int) -> list[tuple[int, int]]:
    """``(first, count)`` of ``parts`` near-equal consecutive chunks of ``range(num_episodes)`` (none empty)."""
    parts = max(1, min(parts, num_episodes))
    bounds = [round(i * num_episodes / parts) for i in range(parts + 1)]
    return [(bounds[i], bounds[i + 1] - bounds[i]) for i in range(parts)]


def evaluate_methods(
    make_env: Callable[[], EnvBase],
    policies: dict,
    num_episodes: int,
    *,
    seed: int = 0,
    max_steps: int = 1000,
    sum_keys: Sequence[str] = ("reward", "cost"),
    progress: bool = False,
    num_envs: int = 1,
    workers: int = 1,
    threads: int = 1,
) -> dict:
    """:func:`evaluate_episodes` of every policy of ``policies`` (name → policy) on the same episodes
    (episode i seeded ``seed + i``). ``workers > 1``: each policy's episodes are split into ``workers``
    consecutive chunks, and all chunks run in that many worker processes
    (:func:`~torchrl_qvirl.trainers.workers.map_in_processes`; ``make_env`` and the policies must then
    pickle: a ``functools.partial``, not a lambda); every episode is the one the sequential loop plays,
    so the results are the same. Returns name → the :func:`evaluate_episodes` dict (``wall_s``: the
    chunks' summed wall time).

    Examples:
        >>> from functools import partial
        >>> from torchrl_qvirl.envs import make_classic_env
        >>> from torchrl_qvirl.experts import UniformRandomPolicy
        >>> from torchrl_qvirl.record import evaluate_methods
        >>> policies = {"random-0": UniformRandomPolicy("CartPole-v1", seed=0), "random-1": UniformRandomPolicy("CartPole-v1", seed=1)}
        >>> out = evaluate_methods(partial(make_classic_env, "CartPole-v1"), policies, 2, seed=0, sum_keys=("reward",))
        >>> sorted(out), len(out["random-0"]["episode_reward"])
        (['random-0', 'random-1'], 2)
    """
    if workers == 1:
        return {name: evaluate_episodes(make_env, policy, num_episodes, seed=seed, max_steps=max_steps, sum_keys=sum_keys,
                                        progress=progress, desc=name, num_envs=num_envs)
                for name, policy in policies.items()}
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    from torchrl_qvirl.trainers.workers import map_in_processes  # here: trainers imports record

    chunks = [(name, first, count) for name in policies for first, count in _episode_chunks(num_episodes, workers)]
    jobs = [(make_env, policies[name], count, seed + first, max_steps, tuple(sum_keys), num_envs)
            for name, first, count in chunks]
    bar = tqdm(total=len(policies) * num_episodes, desc="evaluation", disable=not progress)
    parts = map_in_processes(_evaluate_chunk, jobs, workers=workers, threads=threads,
                             on_result=lambda i, out: bar.update(out["num_episodes"]))
    bar.close()
    out = {}
    for name in policies:  # the chunks in episode order, merged
        mine = [part for (owner, _, _), part in zip(chunks, parts) if owner == name]
        sums = {k: sum((p[f"episode_{k}"] for p in mine), []) for k in sum_keys}
        out[name] = episode_summary(num_episodes, seed, sums, sum((p["episode_lengths"] for p in mine), []),
                                     sum(p["wall_s"] for p in mine))
    return out


def _evaluate_chunk(make_env, policy, count: int, seed: int, max_steps: int, sum_keys: tuple, num_envs: int) -> dict:
    """One chunk of :func:`evaluate_methods` (module level: a worker process imports it by name)."""
    return evaluate_episodes(make_env, policy, count, seed=seed, max_steps=max_steps, sum_keys=sum_keys, num_envs=num_envs)


@torch.no_grad()
def first_episodes(
    env: EnvBase,
    policy,
    n: int,
    max_steps: int,
    *,
    sum_keys: Sequence[str] = ("reward",),
    episode_keys: dict[str, str] | None = None,
    gamma: float | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    must_finish: bool = False,
    postproc: Callable | None = None,
) -> tuple[dict, list[int]]:
    """The first episode (cut at ``max_steps``) of each of the ``n`` sub-envs of a batched, already
    seeded ``env`` (finished sub-envs are reset and ignored): per-episode float64 sums of
    ``("next", k)`` for ``k`` in ``sum_keys`` (discounted Σ_t γ^t r_t when ``gamma`` is given), and
    lengths. ``episode_keys`` maps a name to an entry read at the episode's done instead (e.g.
    ``{"reward": "episode_reward"}``, a ``RewardSum``'s running sum). ``must_finish``: an episode still
    running after ``max_steps`` is an error (an env with a time limit). ``postproc`` rewrites each step's
    ``[n]`` transitions before they are summed (see :func:`evaluate_episodes`). Returns ``({name: [n]}, [n])``."""
    episode_keys = dict(episode_keys or {})
    if hasattr(policy, "reset"):
        policy.reset()
    with set_exploration_type(exploration_type):
        td = env.reset()
        finished = torch.zeros(n, dtype=torch.bool)
        totals = {k: torch.zeros(n, dtype=torch.float64) for k in sum_keys}
        at_done = {k: torch.full((n,), float("nan"), dtype=torch.float64) for k in episode_keys}
        lengths = torch.zeros(n, dtype=torch.long)
        for t in range(max_steps):
            td, td_next = env.step_and_maybe_reset(policy(td))
            if postproc is not None:
                td = postproc(td)
            running = ~finished
            weight = running.double() * (gamma ** t if gamma is not None else 1.0)
            for k in sum_keys:
                totals[k] += weight * td["next", k].reshape(n, -1).sum(-1).double()
            lengths += running.long()
            done = td["next", "done"].reshape(n)
            new = done & running
            for k, key in episode_keys.items():
                at_done[k] = torch.where(new, td["next", key].reshape(n).double(), at_done[k])
            finished |= done
            if finished.all():
                break
            td = td_next
    if must_finish and not finished.all():
        raise RuntimeError(f"{int((~finished).sum())} episodes did not end within {max_steps} steps")
    return {**{k: v.tolist() for k, v in totals.items()}, **{k: v.tolist() for k, v in at_done.items()}}, lengths.tolist()
