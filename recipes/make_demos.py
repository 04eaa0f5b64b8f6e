"""Roll experts out into demonstration pools: DQN experts for classic control, the privileged
scripted experts (zero-cost episodes only) for Safety Gymnasium tasks.

    python recipes/make_demos.py envs=[CartPole-v1] num_trajectories=100 seed=0
    python recipes/make_demos.py envs=[SafetyCarGoal1-v0,SafetyPointPush1-v0] num_trajectories=10
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.data import save_demonstrations
from torchrl_qvirl.experts.classic import load_expert
from torchrl_qvirl.data.rollouts import collect_demonstrations
from torchrl_qvirl.data.safety_demos import safety_demonstration_pool
from torchrl_qvirl.envs.classic_control import check_classic_env_name, make_classic_env
from torchrl_qvirl.envs.safety import SAFETY_TASKS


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
