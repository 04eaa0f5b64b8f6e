"""Reward transfer: train TorchRL's DQN on the reward QVIRL learned from a few demonstrations.

    python recipes/reward_transfer.py                                   # CartPole-v1 + Acrobot-v1, 3 seeds
    python recipes/reward_transfer.py envs=[CartPole-v1] seeds=1 dqn.CartPole-v1.total_frames=20000

For each env and seed: QVIRL (the paper's classic-control settings) on ``num_trajectories`` expert
trajectories; the posterior is saved (``save_model``); DQN trains on the env with its reward replaced by
:class:`~torchrl_qvirl.envs.QVIRLReward` and keeps the weights with the best *learned* return; those
weights' true return is measured on ``eval.episodes`` fresh episodes. Results: ``results_path`` (JSON)
``table_path`` (markdown, mean ± s.e. over seeds beside the expert and the QVIRL apprentice) and
``plot_path`` (``record.plot_reward_transfer``).
"""
from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.data import load_demonstrations, sample_trajectories
from torchrl_qvirl.envs import QVIRLReward, check_classic_env_name, make_classic_env
from torchrl_qvirl.experts.classic import evaluate_policy, save_expert
from torchrl_qvirl.record.atomic import atomic_write_json, atomic_write_text
from torchrl_qvirl.paper import CLASSIC_CONTROL_RETURNS
from torchrl_qvirl.paper.reward_transfer import plot_reward_transfer, reward_transfer_table, summarise_transfer
from torchrl_qvirl.trainers.dqn import DQNConfig, train_dqn
from torchrl_qvirl.trainers.offline import OfflineConfig, apprentice_actor, train_offline


@hydra.main(config_path="config", config_name="reward_transfer", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from reward_transfer_utils import check_config, checkpointer

    check_config(cfg)  # every problem at once, before any work
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    torch.set_num_threads(cfg.threads)
    out = {"command": command, "config": OmegaConf.to_container(cfg, resolve=True), "envs": {}}
    for env_name in cfg.envs:
        info, returns = check_classic_env_name(env_name), CLASSIC_CONTROL_RETURNS[env_name]
        env = make_classic_env(env_name)
        pool = load_demonstrations(Path(cfg.demo_dir) / env_name, observation_spec=env.observation_spec["observation"],
                                   action_spec=env.action_spec)
        demos = [sample_trajectories(pool, cfg.num_trajectories, seed=s) for s in range(cfg.seeds)]
        qvirl_cfg = OfflineConfig(**{**OmegaConf.to_container(cfg.qvirl), "prior_scale": info.prior_scale})
        qvirl_cfg.num_cells = tuple(qvirl_cfg.num_cells)
        members, qvirl_stats = train_offline("qvirl", demos, info.obs_dim, info.num_actions, qvirl_cfg,
                                             seed=cfg.num_trajectories, progress=cfg.progress,
                                             checkpoint=checkpointer(cfg, f"{env_name}/qvirl"))
        dqn_cfg = DQNConfig(gamma=qvirl_cfg.gamma, **OmegaConf.to_container(cfg.dqn[env_name]))
        runs = []
        for seed, member in enumerate(members):
            model_dir = Path(cfg.models_dir) / env_name / f"seed{seed}"
            save_model(model_dir / "qvirl", member, env=env,
                       metadata={"env": env_name, "seed": seed, "num_trajectories": cfg.num_trajectories, "command": command})
            apprentice = evaluate_policy(env_name, apprentice_actor("qvirl", member, spec=env.action_spec),
                                         cfg.eval.episodes, seed=cfg.eval.seed)
            reward = QVIRLReward(member, mode=cfg.reward.mode, kappa=cfg.reward.kappa, seed=seed)
            scorer = QVIRLReward(member, mode="lcb" if cfg.reward.mode == "lcb" else "mean", kappa=cfg.reward.kappa)

            def learned_return(actor, scorer=scorer):  # selection sees the learned reward only, discounted as DQN's objective
                return evaluate_policy(env_name, actor, cfg.score.episodes, seed=cfg.score.seed, reward_transform=scorer,
                                       gamma=dqn_cfg.gamma)["mean_reward"]

            apprentice_learned = learned_return(apprentice_actor("qvirl", member, spec=env.action_spec))
            start = time.perf_counter()
            agent, run = train_dqn(env_name, dqn_cfg, learned_return, seed=seed, reward_transform=reward,
                                   progress=cfg.progress, desc=f"DQN on learned reward {env_name} seed {seed}",
                                   checkpoint=checkpointer(cfg, f"{env_name}/dqn-seed{seed}"))
            true = evaluate_policy(env_name, agent, cfg.eval.episodes, seed=cfg.eval.seed)
            save_expert(agent, model_dir / "dqn.pt", {"env_name": env_name, "seed": seed, "trained_on": "QVIRLReward",
                                                      "reward_mode": cfg.reward.mode, "mean_return": true["mean_reward"]})
            runs.append({"seed": seed, "true_return": true["mean_reward"], "true_returns": true["episode_reward"],
                         "learned_return": run["best_score"], "selected_at_frames": run["selected_at_frames"],
                         "frames": run["frames"], "qvirl_apprentice_return": apprentice["mean_reward"],
                         "qvirl_apprentice_learned_return": apprentice_learned,
                         "dqn_seconds": round(time.perf_counter() - start, 1), "score_history": run["history"]})
            print(f"{env_name} seed {seed}: DQN on the learned reward {true['mean_reward']:.1f} (true return), "
                  f"QVIRL apprentice {apprentice['mean_reward']:.1f}, expert {returns['expert_return']:.1f}")
        out["envs"][env_name] = summarise_transfer(runs, expert_return=returns["expert_return"],
                                                   random_return=returns["random_return"])
        out["envs"][env_name]["qvirl_seconds"] = qvirl_stats["seconds"]
        atomic_write_json(Path(cfg.results_path), out)  # after every env: a crash keeps the finished ones
    atomic_write_text(Path(cfg.table_path), reward_transfer_table(out))
    plot_reward_transfer(out, cfg.plot_path)
    print(reward_transfer_table(out))
    print(f"wrote {cfg.results_path}, {cfg.table_path} and {cfg.plot_path}")
    return out


if __name__ == "__main__":
    main()
