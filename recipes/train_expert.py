"""Train a DQN expert for a classic-control env (paper Sec. 4.1 demonstration pools).

    python recipes/train_expert.py env.name=CartPole-v1
    python recipes/train_expert.py env.name=Acrobot-v1
    nohup python recipes/train_expert.py env.name=LunarLander-v2 checkpoint.dir=ckpt/lunar > /tmp/expert_lunar.log 2>&1 &   # re-run to resume

The library's :func:`~torchrl_qvirl.trainers.dqn.train_dqn` (TorchRL's ``Collector``, ``DQNLoss``
with double DQN and Huber loss, ``SoftUpdate``, ``TensorDictReplayBuffer``). Every
``eval.interval_frames`` the greedy policy is evaluated on ``eval.episodes`` episodes of the env's
return; the best weights so far are kept (training stops early once ``eval.stop_return`` is reached). The selected weights are then
evaluated on ``eval.final_episodes`` fresh episodes and saved to ``output.checkpoint``
together with ``output.results`` (JSON: mean/std return, frames, wall time, command).
"""
from __future__ import annotations

import logging
import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl.envs.classic_control import check_classic_env_name
from torchrl_qvirl.experts.classic import evaluate_policy, save_expert
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.dqn import DQNConfig, train_dqn


def _make_logger(cfg: DictConfig):
    if not cfg.logger.backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"wandb_kwargs": {"mode": "offline", "config": OmegaConf.to_container(cfg, resolve=True)}} \
        if cfg.logger.backend == "wandb" else {}
    return get_logger(cfg.logger.backend, logger_name="results/experts/logs", experiment_name=cfg.logger.exp_name, **kwargs)


def dqn_config(cfg: DictConfig) -> DQNConfig:
    """The recipe's config as the library's :class:`DQNConfig`."""
    return DQNConfig(
        total_frames=int(cfg.collector.total_frames), frames_per_batch=int(cfg.collector.frames_per_batch),
        num_envs=int(cfg.env.num_envs), init_random_frames=int(cfg.collector.init_random_frames),
        eps_start=float(cfg.collector.eps_start), eps_end=float(cfg.collector.eps_end),
        annealing_frames=int(cfg.collector.annealing_frames), lr=float(cfg.optim.lr),
        batch_size=int(cfg.buffer.batch_size), buffer_size=int(cfg.buffer.size), gamma=float(cfg.loss.gamma),
        tau=float(cfg.loss.tau), updates_per_frame=float(cfg.loss.updates_per_frame),
        max_grad_norm=float(cfg.optim.max_grad_norm), loss_function=cfg.loss.loss_function,
        double_dqn=bool(cfg.loss.double_dqn), num_cells=tuple(cfg.network.num_cells), activation=cfg.network.activation,
        eval_interval_frames=int(cfg.eval.interval_frames),
        stop_score=float(cfg.eval.stop_return) if cfg.eval.stop_return is not None else None,
    )


@hydra.main(config_path="config", config_name="train_expert", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from config_checks import check_train_expert

    check_train_expert(cfg)  # every problem at once, before any work
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # one INFO line per eval env otherwise
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    env_name = cfg.env.name
    check_classic_env_name(env_name)
    torch.set_num_threads(int(cfg.num_threads))
    dqn = dqn_config(cfg)
    logger = _make_logger(cfg)

    def true_return(actor) -> float:  # model selection on the env's return (an expert may see it)
        return evaluate_policy(env_name, actor, int(cfg.eval.episodes), seed=int(cfg.eval.seed))["mean"]

    checkpoint = None
    if cfg.checkpoint.dir:  # the same command resumes (a checkpoint of another config is refused)
        tag = {k: v for k, v in OmegaConf.to_container(cfg, resolve=True).items() if k not in ("checkpoint", "logger", "output")}
        checkpoint = Checkpointer(Path(cfg.checkpoint.dir), every=int(cfg.checkpoint.every), tag=tag)
    actor, run = train_dqn(env_name, dqn, true_return, seed=int(cfg.seed), logger=logger, checkpoint=checkpoint)
    frames, updates, train_seconds = run["frames"], run["updates"], run["train_seconds"]
    stopped_early, eval_seconds = run["stopped_early"], run["score_seconds"]
    best = {"frames": run["selected_at_frames"]}
    history = [{"frames": h["frames"], "updates": h["updates"], "mean": h["score"], "wall_s": h["wall_s"]} for h in run["history"]]

    # --- final evaluation of the selected weights on fresh seeds, then save
    te = time.perf_counter()
    final = evaluate_policy(env_name, actor, int(cfg.eval.final_episodes), seed=int(cfg.eval.final_seed))
    final_eval_seconds = time.perf_counter() - te
    print(f"[{env_name}] selected weights from frame {best['frames']}: {final['mean']:.2f} ± {final['std']:.2f} "
          f"over {final['num_episodes']} episodes (train {train_seconds:.0f}s, final eval {final_eval_seconds:.0f}s)")

    metadata = {
        "env_name": env_name,
        "algorithm": "DQN (double, Huber, SoftUpdate)",
        "num_cells": list(cfg.network.num_cells),
        "activation": cfg.network.activation,
        "training_frames": frames,
        "selected_at_frames": best["frames"],
        "gradient_updates": updates,
        "mean_return": final["mean"],
        "std_return": final["std"],
        "eval_episodes": final["num_episodes"],
        "eval_seed": int(cfg.eval.final_seed),
        "seed": int(cfg.seed),
    }
    ckpt = save_expert(actor, cfg.output.checkpoint, metadata)
    out = {
        "env_name": env_name,
        "algorithm": metadata["algorithm"],
        "mean_return": final["mean"],
        "std_return": final["std"],
        "min_return": min(final["returns"]),
        "max_return": max(final["returns"]),
        "eval_episodes": final["num_episodes"],
        "eval_seed": final["seed"],
        "returns": [round(r, 3) for r in final["returns"]],
        "mean_episode_length": sum(final["lengths"]) / len(final["lengths"]),
        "training_frames": frames,
        "selected_at_frames": best["frames"],
        "gradient_updates": updates,
        "stopped_early": stopped_early,
        "resumed_from": run["resumed_from"],
        "train_wall_time_s": round(train_seconds, 1),
        "periodic_eval_wall_time_s": round(eval_seconds, 1),
        "final_eval_wall_time_s": round(final_eval_seconds, 1),
        "torch_num_threads": torch.get_num_threads(),
        "checkpoint": str(ckpt),
        "checkpoint_bytes": ckpt.stat().st_size,
        "command": command,
        "eval_history": history,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    out["config"].pop("presets", None)
    results_path = Path(cfg.output.results)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(results_path, out)
    print(f"wrote {ckpt} ({out['checkpoint_bytes'] / 1024:.0f} KB) and {results_path}")
    return out


if __name__ == "__main__":
    main()
