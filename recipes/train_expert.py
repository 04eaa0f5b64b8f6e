"""Train an expert: DQN for a classic-control env (Sec. 4.1 demonstration pools), SAC for a MuJoCo
task (Sec. 4.2, Table 1; hours here, so checkpointed and resumed).

    python recipes/train_expert.py env.name=CartPole-v1
    python recipes/train_expert.py env.name=Acrobot-v1
    nohup python recipes/train_expert.py env.name=Hopper-v4 checkpoint.dir=ckpt/hopper > logs/hopper.log 2>&1 &   # re-run to resume
    nohup python recipes/train_expert.py env.name=LunarLander-v2 checkpoint.dir=ckpt/lunar > /tmp/expert_lunar.log 2>&1 &   # re-run to resume
    python recipes/train_expert.py env.name=Hopper-v4 checkpoint.dir=ckpt/hopper sac.total_frames=449000   # end a run now

A resumed run may change only its stopping criteria (``STOPPING_KEYS``: more frames to train on, or fewer
to end at once with the best weights so far); any other change of config is refused.

The library's :func:`~torchrl_qvirl.trainers.dqn.train_dqn` (TorchRL's ``Collector``, ``DQNLoss``
with double DQN and Huber loss, ``SoftUpdate``, ``TensorDictReplayBuffer``). Every
``eval.interval_frames`` the greedy policy is evaluated on ``eval.episodes`` episodes of the env's
return; the best weights so far are kept (training stops early once ``eval.stop_return`` is reached). The selected weights are then
evaluated on ``eval.final_episodes`` fresh episodes and saved to ``output.checkpoint``
together with ``output.results`` (JSON: mean/std return, frames, wall time, command) and the training
curve beside it (PNG). With ``output.save_best`` (default) the same three files are also written, marked
``provisional``, at every new best periodic score: an expert trained over several processes is on disk (and can be
committed) from its first evaluation on, not only in the checkpoint.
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

from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS, check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.experts.classic import evaluate_policy, save_expert
from torchrl_qvirl.experts.mujoco import save_sac_expert
from torchrl_qvirl.record.evaluate import evaluate_episodes
from torchrl_qvirl.record.experts import count_training_processes, plot_training_curve
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.dqn import DQNConfig, train_dqn
from torchrl_qvirl.trainers.sac import SACConfig, train_sac


def _resolved(cfg: DictConfig) -> dict:
    """The config as a plain dict; for a MuJoCo task without the DQN sections (they interpolate the
    classic-control presets, which have no entry for it)."""
    mujoco = cfg.env.name in MUJOCO_ENVS
    drop = ("collector", "buffer", "optim", "loss", "network", "presets") if mujoco else ("sac", "presets")
    out = {}
    for key, value in cfg.items():
        if key in drop:
            continue
        if key == "eval" and mujoco:  # interval_frames / stop_return are classic-control presets' (sac.* here)
            value = {k: value[k] for k in ("seed", "final_episodes", "final_seed")}
        out[key] = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    return out


# When to stop is not part of a run's identity: the steps up to any stop are the same, so a resumed run
# may be given more frames (train on) or fewer / a stop score (end now, with the best weights so far).
STOPPING_KEYS = {"sac": ("total_frames", "stop_score"), "collector": ("total_frames",), "eval": ("stop_return",)}


def checkpoint_tag(cfg: DictConfig) -> dict:
    """The resolved config a checkpoint must match on resume: all of it but the checkpoint, logger and
    output sections and the stopping criteria (``STOPPING_KEYS``)."""
    tag = {k: v for k, v in _resolved(cfg).items() if k not in ("checkpoint", "logger", "output")}
    for section, keys in STOPPING_KEYS.items():
        if isinstance(tag.get(section), dict):
            tag[section] = {k: v for k, v in tag[section].items() if k not in keys}
    return tag


def _make_logger(cfg: DictConfig):
    if not cfg.logger.backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"wandb_kwargs": {"mode": "offline", "config": _resolved(cfg)}} if cfg.logger.backend == "wandb" else {}
    return get_logger(cfg.logger.backend, logger_name="outputs/experts/logs", experiment_name=cfg.logger.exp_name, **kwargs)


def _returns(env_name: str, actor, num_episodes: int, seed: int) -> dict:
    """Greedy episodes' returns: classic control in vectorised chunks, MuJoCo one episode per seed."""
    if env_name not in MUJOCO_ENVS:
        return evaluate_policy(env_name, actor, num_episodes, seed=seed)
    spec = check_mujoco_env_name(env_name)
    return evaluate_episodes(lambda: make_mujoco_env(env_name), actor, num_episodes, seed=seed,
                             max_steps=spec.max_episode_steps, sum_keys=("reward",))


def _curve(history: list[dict]) -> list[dict]:
    """The run's periodic scores as the results file's ``eval_history`` rows (``mean`` is the score)."""
    return [{"frames": h["frames"], "updates": h["updates"], "mean": h["score"], "wall_s": h["wall_s"]} for h in history]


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
    mujoco = env_name in MUJOCO_ENVS
    torch.set_num_threads(int(cfg.num_threads))
    logger = _make_logger(cfg)
    periodic_episodes = int(cfg.sac.eval_episodes) if mujoco else int(cfg.eval.episodes)

    def true_return(actor) -> float:  # model selection on the env's return (an expert may see it)
        return _returns(env_name, actor, periodic_episodes, int(cfg.eval.seed))["mean_reward"]

    algorithm = "SAC (TorchRL SACLoss, 2 Q-nets, auto-tuned temperature)" if mujoco else "DQN (double, Huber, SoftUpdate)"
    base_metadata = {"env_name": env_name, "algorithm": algorithm,
                     "num_cells": list(cfg.sac.num_cells if mujoco else cfg.network.num_cells),
                     "activation": "relu" if mujoco else cfg.network.activation, "seed": int(cfg.seed)}
    save = save_sac_expert if mujoco else save_expert
    results_path = Path(cfg.output.results)

    def save_best(actor, record: dict) -> None:
        """The best weights so far, written at once (marked provisional) with the curve up to now: a run cut off
        before its end, or whose checkpoint is lost, leaves them in output.checkpoint / output.results."""
        history = _curve(record["history"])
        ckpt = save(actor, cfg.output.checkpoint, {**base_metadata, "provisional": True, "periodic_score": record["score"],
                                                  "selected_at_frames": record["frames"]})
        atomic_write_json(results_path, {
            "env_name": env_name, "algorithm": algorithm, "provisional": True,
            "note": "best weights so far of a run still training (or cut off): periodic_score is the model-selection "
                    "evaluation's mean, not the final one", "periodic_score": record["score"],
            "selected_at_frames": record["frames"], "gradient_updates": record["updates"], "checkpoint": str(ckpt),
            "command": command, "eval_history": history, "config": _resolved(cfg)})
        plot_training_curve(history, results_path.with_suffix(".png"), f"{algorithm.split()[0]} {env_name} (in progress)",
                            selected_at=record["frames"])

    on_best = save_best if cfg.output.save_best else None
    checkpoint = None
    if cfg.checkpoint.dir:  # the same command resumes (a checkpoint of another config is refused)
        checkpoint = Checkpointer(Path(cfg.checkpoint.dir), every=int(cfg.checkpoint.every), tag=checkpoint_tag(cfg))
    if mujoco:
        sac = {k: v for k, v in OmegaConf.to_container(cfg.sac, resolve=True).items() if k != "eval_episodes"}
        if sac.get("snapshot_score") == "auto":
            sac["snapshot_score"] = check_mujoco_env_name(env_name).medium_return
        actor, run = train_sac(env_name, SACConfig(**sac), true_return, seed=int(cfg.seed), logger=logger,
                               checkpoint=checkpoint, snapshot_dir=cfg.output.snapshot_dir, on_best=on_best)
    else:
        actor, run = train_dqn(env_name, dqn_config(cfg), true_return, seed=int(cfg.seed), logger=logger,
                               checkpoint=checkpoint, on_best=on_best)
    frames, updates, train_seconds = run["frames"], run["updates"], run["train_seconds"]
    stopped_early, eval_seconds = run["stopped_early"], run["score_seconds"]
    best = {"frames": run["selected_at_frames"]}
    history = _curve(run["history"])

    # --- final evaluation of the selected weights on fresh seeds, then save
    te = time.perf_counter()
    final = _returns(env_name, actor, int(cfg.eval.final_episodes), int(cfg.eval.final_seed))
    final_eval_seconds = time.perf_counter() - te
    print(f"[{env_name}] selected weights from frame {best['frames']}: {final['mean_reward']:.2f} ± {final['std_reward']:.2f} "
          f"over {final['num_episodes']} episodes (train {train_seconds:.0f}s, final eval {final_eval_seconds:.0f}s)")

    metadata = {
        **base_metadata,
        "training_frames": frames,
        "selected_at_frames": best["frames"],
        "gradient_updates": updates,
        "mean_return": final["mean_reward"],
        "std_return": final["std_reward"],
        "eval_episodes": final["num_episodes"],
        "eval_seed": int(cfg.eval.final_seed),
    }
    ckpt = save(actor, cfg.output.checkpoint, metadata)
    out = {
        "env_name": env_name,
        "algorithm": metadata["algorithm"],
        "mean_return": final["mean_reward"],
        "std_return": final["std_reward"],
        "min_return": min(final["episode_reward"]),
        "max_return": max(final["episode_reward"]),
        "eval_episodes": final["num_episodes"],
        "eval_seed": final["seed"],
        "returns": [round(r, 3) for r in final["episode_reward"]],
        "mean_episode_length": sum(final["episode_lengths"]) / len(final["episode_lengths"]),
        "training_frames": frames,
        "selected_at_frames": best["frames"],
        "gradient_updates": updates,
        "stopped_early": stopped_early,
        "resumed_from": run["resumed_from"],
        "training_processes": count_training_processes(history),  # processes the run was trained in (resumes + 1)
        "train_wall_time_s": round(train_seconds, 1),  # this process's; eval_history's wall_s restarts per process
        "periodic_eval_wall_time_s": round(eval_seconds, 1),
        "final_eval_wall_time_s": round(final_eval_seconds, 1),
        "torch_num_threads": torch.get_num_threads(),
        "checkpoint": str(ckpt),
        "checkpoint_bytes": ckpt.stat().st_size,
        "command": command,
        "eval_history": history,
        "config": _resolved(cfg),
    }
    atomic_write_json(results_path, out)
    curve = plot_training_curve(history, results_path.with_suffix(".png"), f"{metadata['algorithm'].split()[0]} {env_name}",
                                selected_at=best["frames"], final=(final["mean_reward"], final["std_reward"]))
    print(f"wrote {ckpt} ({out['checkpoint_bytes'] / 1024:.0f} KB), {results_path} and {curve}")
    return out


if __name__ == "__main__":
    main()
