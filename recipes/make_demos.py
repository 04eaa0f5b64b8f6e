"""Roll experts out into demonstration pools: DQN experts for classic control, the privileged
scripted experts (zero-cost episodes only) for Safety Gymnasium tasks.

    python recipes/make_demos.py envs=[CartPole-v1] num_trajectories=100 seed=0
    python recipes/make_demos.py envs=[SafetyCarGoal1-v0,SafetyPointPush1-v0] num_trajectories=10
    python recipes/make_demos.py envs=[Hopper-v4] num_trajectories=10 mujoco.dataset_steps=1000000
    python recipes/make_demos.py envs=[Hopper-v4] num_trajectories=10 mujoco.only_demonstrations=true
    python recipes/make_demos.py envs=[Walker2d-v4] mujoco.dataset_steps=300000 mujoco.demonstrations=false 'mujoco.datasets=[medium]'

MuJoCo tasks (Table 1): the SAC expert's demonstration pool plus the D4RL-style datasets
``<mujoco.dataset_dir>/<task>-{medium,medium-replay,medium-expert}`` from the expert, the medium snapshot
policy and its replay (saved by ``recipes/train_expert.py``; ``torchrl_qvirl.data.mujoco_datasets``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig
from torchrl.envs.utils import ExplorationType

from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.data import load_demonstrations, save_demonstrations
from torchrl_qvirl.data.mujoco_datasets import D4RL_DATASETS, d4rl_style_datasets
from torchrl_qvirl.experts.classic import load_expert
from torchrl_qvirl.data.rollouts import collect_demonstrations
from torchrl_qvirl.data.safety_demos import safety_demonstration_pool
from torchrl_qvirl.envs.classic_control import check_classic_env_name, make_classic_env
from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS, check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.envs.safety import SAFETY_TASKS
from torchrl_qvirl.experts.mujoco import load_sac_expert


def _mujoco_pools(cfg: DictConfig, name: str) -> dict:
    """The SAC expert's demonstration pool (``num_trajectories`` episodes in ``mujoco.expert_mode``) and the three
    D4RL-style datasets from the expert, the medium snapshot policy and its replay."""
    info = check_mujoco_env_name(name)
    env = make_mujoco_env(name)
    specs = dict(observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    expert = load_sac_expert(Path(cfg.expert_dir) / f"{name}.pt")
    mode = ExplorationType[str(cfg.mujoco.expert_mode).upper()]  # random | deterministic (checked)
    stats = None
    if cfg.mujoco.get("demonstrations", True):  # false: keep the pool under out_dir as it is (datasets only)
        demos, stats = collect_demonstrations(lambda: make_mujoco_env(name), expert, cfg.num_trajectories, seed=cfg.seed,
                                              max_steps=info.max_episode_steps, exploration_type=mode)
        stats["expert_mode"] = cfg.mujoco.expert_mode
        save_demonstrations(demos, Path(cfg.out_dir) / name, **specs)
        atomic_write_json(Path(cfg.out_dir) / f"{name}.json", {"env": name, "seed": cfg.seed, **stats})
    if cfg.mujoco.only_demonstrations:
        return {"env": name, "demonstrations": stats, "seed": cfg.seed}
    snapshot = Path(cfg.mujoco.snapshot_dir.format(task=name))
    medium = load_sac_expert(snapshot / "policy.pt")
    replay = None
    if (snapshot / "replay").exists():
        replay = load_demonstrations(snapshot / "replay", **specs)
    else:  # medium-replay is that SAC run's own buffer: nothing here can remake it
        print(f"warning: no replay at {snapshot / 'replay'}: {name}-medium-replay is not made (medium and medium-expert are)",
              file=sys.stderr)
    kinds = tuple(cfg.mujoco.get("datasets") or D4RL_DATASETS)
    pools, data_stats = d4rl_style_datasets(lambda: make_mujoco_env(name), expert, medium, replay,
                                            int(cfg.mujoco.dataset_steps), seed=cfg.seed, max_steps=info.max_episode_steps,
                                            kinds=kinds)
    for kind, pool in pools.items():
        save_demonstrations(pool, Path(cfg.mujoco.dataset_dir) / f"{name}-{kind}", **specs)
    out = {"env": name, "demonstrations": stats, "datasets": data_stats, "seed": cfg.seed, "kinds": list(kinds),
           "dataset_steps": int(cfg.mujoco.dataset_steps)}
    atomic_write_json(Path(cfg.mujoco.dataset_dir) / f"{name}.json", out)
    return out


@hydra.main(config_path="config", config_name="make_demos", version_base="1.3")
def main(cfg: DictConfig) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from config_checks import check_make_demos

    check_make_demos(cfg)  # every problem at once, before any work
    for name in cfg.envs:
        if name in SAFETY_TASKS:
            pool, stats = safety_demonstration_pool(name, cfg.num_trajectories, seed=cfg.seed, directory=cfg.out_dir,
                                                    progress=cfg.get("progress", True))
            print(json.dumps(stats))
            continue
        if name in MUJOCO_ENVS:
            print(json.dumps(_mujoco_pools(cfg, name)))
            continue
        info = check_classic_env_name(name)
        policy = load_expert(Path(cfg.expert_dir) / f"{name}.pt")
        pool, stats = collect_demonstrations(
            lambda: make_classic_env(name), policy, cfg.num_trajectories,
            seed=cfg.seed, max_steps=info.max_episode_steps,
        )
        out = Path(cfg.out_dir) / name  # replaced atomically by save_demonstrations (the old pool survives a crash)
        env = make_classic_env(name)
        save_demonstrations(pool, out, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
        stats |= {"env": name, "transitions": pool.batch_size[0], "seed": cfg.seed, "path": str(out)}
        atomic_write_json(out.parent / f"{name}.json", stats)
        print(json.dumps(stats))


if __name__ == "__main__":
    main()
