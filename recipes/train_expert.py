"""Train a DQN expert for a classic-control env (paper Sec. 4.1 demonstration pools).

    python recipes/train_expert.py env.name=CartPole-v1
    python recipes/train_expert.py env.name=Acrobot-v1
    nohup python recipes/train_expert.py env.name=LunarLander-v2 > /tmp/expert_lunar.log 2>&1 &

Structure after TorchRL's ``sota-implementations/dqn``: a ``Collector`` runs an
epsilon-greedy ``QValueActor`` on in-process vectorised envs, frames go to a
``TensorDictReplayBuffer(LazyTensorStorage)``, and ``DQNLoss`` (double DQN, Huber) is
optimised with Adam and a ``SoftUpdate`` target network. Every ``eval.interval_frames`` the
greedy policy is evaluated on ``eval.episodes`` episodes; the best weights so far are kept
(training stops early once ``eval.stop_return`` is reached). The selected weights are then
evaluated on ``eval.final_episodes`` fresh episodes and saved to ``output.checkpoint``
together with ``output.results`` (JSON: mean/std return, frames, wall time, command).
"""
from __future__ import annotations

import copy
import logging
import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, SoftUpdate
from tqdm import tqdm

from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.experts.classic import evaluate_policy, make_expert_policy, save_expert
from torchrl_qvirl.envs.classic_control import check_classic_env_name, make_classic_env


def _make_logger(cfg: DictConfig):
    if not cfg.logger.backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"wandb_kwargs": {"mode": "offline", "config": OmegaConf.to_container(cfg, resolve=True)}} \
        if cfg.logger.backend == "wandb" else {}
    return get_logger(cfg.logger.backend, logger_name="results/experts/logs", experiment_name=cfg.logger.exp_name, **kwargs)


@hydra.main(config_path="config", config_name="train_expert", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # one INFO line per eval env otherwise
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    env_name = cfg.env.name
    check_classic_env_name(env_name)
    torch.set_num_threads(int(cfg.num_threads))
    torch.manual_seed(cfg.seed)
    num_envs = int(cfg.env.num_envs)
    frames_per_batch = int(cfg.collector.frames_per_batch)
    if frames_per_batch % num_envs:
        raise ValueError(f"collector.frames_per_batch ({frames_per_batch}) must be a multiple of env.num_envs ({num_envs})")

    # --- model: greedy actor (the expert) + epsilon-greedy exploration for collection
    actor = make_expert_policy(env_name, num_cells=cfg.network.num_cells, activation=cfg.network.activation)
    greedy = EGreedyModule(
        actor.spec["action"],
        eps_init=cfg.collector.eps_start,
        eps_end=cfg.collector.eps_end,
        annealing_num_steps=int(cfg.collector.annealing_frames),
    )
    explore_policy = TensorDictSequential(actor, greedy)

    # --- loss, target network, optimiser, buffer
    loss_module = DQNLoss(
        actor, loss_function=cfg.loss.loss_function, delay_value=True,
        double_dqn=bool(cfg.loss.double_dqn), action_space="categorical",
    )
    loss_module.make_value_estimator(gamma=cfg.loss.gamma)
    target_updater = SoftUpdate(loss_module, tau=cfg.loss.tau)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.optim.lr)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(cfg.buffer.size)), batch_size=int(cfg.buffer.batch_size)
    )

    collector = Collector(
        lambda: make_classic_env(env_name, seed=cfg.seed, num_envs=num_envs),
        explore_policy,
        frames_per_batch=frames_per_batch,
        total_frames=int(cfg.collector.total_frames),
        init_random_frames=int(cfg.collector.init_random_frames),
        device="cpu",
        auto_register_policy_transforms=False,  # an MLP Q-actor needs no InitTracker
    )
    logger = _make_logger(cfg)

    # --- training loop
    updates_per_batch = max(1, round(float(cfg.loss.updates_per_frame) * frames_per_batch))
    eval_interval = int(cfg.eval.interval_frames)
    stop_return = float(cfg.eval.stop_return) if cfg.eval.stop_return is not None else float("inf")
    best = {"mean": -float("inf"), "frames": 0, "state_dict": copy.deepcopy(actor.state_dict())}
    history: list[dict] = []
    frames, updates, next_eval = 0, 0, eval_interval
    recent_returns: list[float] = []
    eval_seconds = 0.0
    t0 = time.perf_counter()
    pbar = tqdm(total=int(cfg.collector.total_frames), desc=env_name, mininterval=5.0)

    def periodic_eval():
        nonlocal eval_seconds
        te = time.perf_counter()
        actor.eval()
        res = evaluate_policy(env_name, actor, int(cfg.eval.episodes), seed=int(cfg.eval.seed))
        actor.train()
        eval_seconds += time.perf_counter() - te
        entry = {"frames": frames, "updates": updates, "mean": res["mean"], "std": res["std"],
                 "wall_s": round(time.perf_counter() - t0, 1)}
        history.append(entry)
        if res["mean"] > best["mean"]:
            best.update(mean=res["mean"], frames=frames, state_dict=copy.deepcopy(actor.state_dict()))
        tqdm.write(f"[{env_name}] frames {frames} updates {updates} eval {res['mean']:.1f} ± {res['std']:.1f} "
                   f"(best {best['mean']:.1f} @ {best['frames']}) eps {greedy.eps.item():.3f} "
                   f"t {entry['wall_s']:.0f}s")
        if logger is not None:
            logger.log_scalar("eval/return", res["mean"], step=frames)
        return res["mean"]

    stopped_early = False
    for data in collector:
        n = data.numel()
        frames += n
        pbar.update(n)
        buffer.extend(data.reshape(-1))
        done = data["next", "done"].squeeze(-1)
        if done.any():
            recent_returns = (recent_returns + data["next", "episode_reward"].squeeze(-1)[done].tolist())[-50:]
        if frames >= int(cfg.collector.init_random_frames):
            for _ in range(updates_per_batch):
                batch = buffer.sample()
                loss = loss_module(batch)["loss"]
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.optim.max_grad_norm)
                optimizer.step()
                target_updater.step()
                updates += 1
            greedy.step(n)
            collector.update_policy_weights_()
        if recent_returns:
            train_ret = sum(recent_returns) / len(recent_returns)
            pbar.set_postfix(train_return=f"{train_ret:.1f}", eps=f"{greedy.eps.item():.2f}", refresh=False)
            if logger is not None:
                logger.log_scalar("train/episode_return", train_ret, step=frames)
        if frames >= next_eval:
            next_eval += eval_interval
            if periodic_eval() >= stop_return:
                stopped_early = True
                break
    if not stopped_early and (not history or history[-1]["frames"] != frames):
        periodic_eval()
    pbar.close()
    collector.shutdown()
    train_seconds = time.perf_counter() - t0

    # --- final evaluation of the selected weights on fresh seeds, then save
    actor.load_state_dict(best["state_dict"])
    actor.eval()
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
