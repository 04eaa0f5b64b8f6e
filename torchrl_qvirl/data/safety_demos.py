"""Demonstration pools of the privileged Safety Gymnasium experts, cached on disk."""
from __future__ import annotations

import json
from pathlib import Path

from torchrl_qvirl.data.demonstrations import (DemonstrationError, load_demonstrations, sample_trajectories,
                                               save_demonstrations)
from torchrl_qvirl.data.rollouts import collect_demonstrations
from torchrl_qvirl.envs.safety import check_safety_task_name, has_scripted_expert, make_safety_env
from torchrl_qvirl.experts.safety import NoScriptedExpertError, _no_expert_message, make_safety_expert
from torchrl_qvirl.record.atomic import atomic_write_json

__all__ = ["safety_demonstration_pool"]


_STATS_KEYS = ("num_trajectories", "seed")


def _read_stats(path: Path) -> dict:
    """A cached pool's stats file, or :class:`DemonstrationError` naming it (delete it to rebuild the pool)."""
    try:
        stats = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DemonstrationError(f"{path}: unreadable pool stats ({type(err).__name__}: {err}); delete it to "
                                 "rebuild the pool") from None
    missing = [k for k in _STATS_KEYS if not isinstance(stats, dict) or k not in stats]
    if missing:
        raise DemonstrationError(f"{path}: pool stats without {missing}; delete it to rebuild the pool")
    return stats


def safety_demonstration_pool(name: str, num_trajectories: int = 10, *, seed: int = 0, directory=None,
                              progress: bool = False, action_noise: float = 0.0):
    """Zero-cost demonstrations of the privileged scripted expert on Safety task ``name``.

    Episodes are tried with seeds ``seed, seed + 1, ...`` and kept only when their episode cost is
    0 (the paper: demonstrations "that never violate the constraints"); the pool stores the
    observation the apprentice sees, not the privileged state. With ``directory``, the pool is
    cached as ``directory/<name>`` (tensordict memmap) plus ``directory/<name>.json`` (stats) and
    reused when it has at least ``num_trajectories`` trajectories made with the same seed.

    ``action_noise`` > 0 perturbs the expert's actions by Gaussian noise of std ``action_noise`` times the
    clean expert's largest |action| per coordinate (over the clean pool of the same seed and size, made or
    loaded first: 1 on SafetyPointGoal1, whose expert saturates; 0.02 on SafetyCarGoal1), seeded with
    ``seed``; only the zero-cost episodes are kept, as always. Such a pool is cached apart, as
    ``directory/<name>-noise<action_noise>``.

    Returns ``(pool [N], stats)``; stats has the kept expert's mean/std reward, the fraction of
    episodes kept, the number tried.
    """
    spec = check_safety_task_name(name)
    env = make_safety_env(name)
    obs_spec, act_spec = env.observation_spec["observation"], env.action_spec
    path = stats_path = None
    if directory is not None:
        stem = name if action_noise == 0.0 else f"{name}-noise{action_noise:g}"
        path = Path(directory) / stem
        stats_path = path.parent / f"{stem}.json"
        if path.exists() and stats_path.exists():
            stats = _read_stats(stats_path)
            if (stats["num_trajectories"] >= num_trajectories and stats["seed"] == seed
                    and stats.get("action_noise", 0.0) == action_noise):
                pool = load_demonstrations(path, observation_spec=obs_spec, action_spec=act_spec)
                if stats["num_trajectories"] > num_trajectories:
                    pool = sample_trajectories(pool, num_trajectories, seed=seed)
                return pool, stats
    if not has_scripted_expert(name):  # before any rollout: say how to bring demonstrations
        raise NoScriptedExpertError(_no_expert_message(name))
    noise = {}
    if action_noise > 0.0:
        clean, _ = safety_demonstration_pool(name, num_trajectories, seed=seed, directory=directory, progress=progress)
        scale = clean["action"].abs().amax(0)
        noise = dict(action_noise=action_noise, noise_seed=seed, noise_scale=scale.tolist())
    expert = make_safety_expert(env, name, **noise)
    pool, stats = collect_demonstrations(
        lambda: env, expert, num_trajectories, seed=seed, max_steps=spec.max_episode_steps,
        keep=lambda r: float(r["next", "cost"].sum()) == 0.0, extra_keys=(("next", "cost"),), progress=progress,
    )
    stats |= {"task": name, "seed": seed, "transitions": pool.batch_size[0], "expert": "privileged scripted",
              "action_noise": action_noise, "noise_scale": noise.get("noise_scale")}
    if path is not None:  # replaces a pool there; refuses a folder of other files
        save_demonstrations(pool, path, observation_spec=obs_spec, action_spec=act_spec)
        atomic_write_json(stats_path, stats)
    return pool, stats

