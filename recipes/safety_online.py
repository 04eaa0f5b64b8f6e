"""Online QVIRL on Safety Gymnasium (Sec. 4.3, Table 2): a risk-averse apprentice avoids hazards.

    python recipes/safety_online.py                                     # small default, <= 15 min
    python recipes/safety_online.py env.name=SafetyCarGoal1-v0 train.iterations=20000 logger.backend=csv
    python recipes/safety_online.py --config-name safety_online_paper env.name=SafetyPointPush1-v0 seed=1
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
from torchrl_qvirl.record import evaluate_episodes, make_logger, plot_safety_table, safety_table_markdown
from torchrl_qvirl.trainers.online import OnlineConfig, train_online


@hydra.main(config_path="config", config_name="safety_online", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    # imported here, not at the top: a launcher that ships main() to another process (submitit)
    # unpickles it where recipes/ is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from safety_utils import (check_config, checkpointer, collection_env, logger_run_id, make_qvirl, recipe_action_spec,
                              safety_demonstrations, train_avril, train_bc)

    check_config(cfg)  # every problem at once, before any work
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    name, spec = cfg.env.name, check_safety_task_name(cfg.env.name)
    make_env = lambda: make_safety_env(name)  # noqa: E731
    env_action_spec = make_env().action_spec
    logger = make_logger(cfg.logger.backend, f"safety_online-{name}-seed{cfg.seed}", log_dir=cfg.logger.log_dir,
                         project=cfg.logger.project, mode=cfg.logger.mode,
                         config=OmegaConf.to_container(cfg, resolve=True), run_id=logger_run_id(cfg))

    demos, demo_stats = safety_demonstrations(cfg)
    action_spec = recipe_action_spec(cfg, env_action_spec, demos)  # env.action_box: the env's box or the demonstrations'
    print(f"{demo_stats['num_trajectories']} zero-cost demonstrations ({demos.batch_size[0]} transitions), "
          f"expert reward {demo_stats['mean_return']:.2f}, kept {demo_stats['fraction_kept']:.0%} of episodes")

    bc = train_bc(cfg, action_spec, demos, logger) if ("bc" in cfg.baselines or cfg.actor.proposal == "bc") else None
    loss, replay, apprentices, policy_losses = make_qvirl(cfg, action_spec, demos,
                                                          proposal=bc if cfg.actor.proposal == "bc" else None)
    online = OnlineConfig(iterations=cfg.train.iterations, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                          collect_every=cfg.train.collect_every, frames_per_collect=cfg.train.frames_per_collect,
                          action_noise=cfg.train.action_noise, num_envs=cfg.train.get("collect_envs", 1), seed=cfg.seed,
                          policy_lr=cfg.actor.policy_lr)
    train_stats = train_online(loss, replay, collection_env(cfg, demos, action_spec), apprentices["QVIRL-mean"], online, logger=logger,
                               progress=cfg.progress, policy_losses=policy_losses, checkpoint=checkpointer(cfg, "qvirl"),
                               action_spec=action_spec)
    if "bc" in cfg.baselines:
        apprentices["BC"] = bc
    if "avril" in cfg.baselines:
        apprentices["AVRIL"] = train_avril(cfg, action_spec, demos, make_env, logger)
    if "avril_online" in cfg.baselines:
        apprentices["AVRIL-online"] = train_avril(cfg, action_spec, demos, make_env, logger, online=True)

    models = Path(cfg.models_dir) / name / f"seed{cfg.seed}"
    # the env's spec (what load_model(env=...) checks); the loss keeps its own box among its arguments
    save_model(models / "qvirl", loss, action_spec=env_action_spec, metadata={"task": name, "seed": cfg.seed})
    for method, policy in apprentices.items():  # every apprentice's weights (BC, AVRIL, policy actors, ...)
        if policy.state_dict():
            atomic_torch_save(policy.state_dict(), models / f"{method}.pt")
    table = {}
    for method, policy in apprentices.items():
        ev = evaluate_episodes(make_env, policy, cfg.eval.episodes, seed=cfg.eval.seed,
                               max_steps=cfg.eval.max_steps or spec.max_episode_steps, progress=cfg.progress,
                               desc=method, num_envs=cfg.eval.get("num_envs", 1))
        table[method] = {k: ev[k] for k in ("mean_reward", "sem_reward", "mean_cost", "sem_cost",
                                              "episode_reward", "episode_cost")}
        if logger is not None:
            for k in ("mean_reward", "mean_cost"):
                logger.log_scalar(f"eval/{method}/{k}", ev[k], step=cfg.train.iterations)
    print(safety_table_markdown({name: table}))
    out = {
        "task": name, "seed": cfg.seed, "table": table, "demonstrations": demo_stats,
        "train": {k: train_stats[k] for k in ("seconds", "online_frames", "resumed_from")}, "history": train_stats["history"],
        "wall_seconds": time.perf_counter() - start, "config": OmegaConf.to_container(cfg, resolve=True),
    }
    results = Path(cfg.results_dir)
    results.mkdir(parents=True, exist_ok=True)
    stem = f"safety_{name}" if cfg.seed == 0 else f"safety_{name}_seed{cfg.seed}"  # one file per seed
    path = results / f"{stem}.json"
    atomic_write_json(path, out)
    plot_safety_table(table, results / f"{stem}.png", title=f"{name} (seed {cfg.seed})")
    print(f"wrote {path} ({out['wall_seconds'] / 60:.1f} min)")
    if logger is not None and cfg.logger.backend == "wandb":
        import wandb

        wandb.finish()
    return out


if __name__ == "__main__":
    main()
