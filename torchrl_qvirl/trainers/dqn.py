"""DQN on a classic-control env, for the experts (``recipes/train_expert.py``) and for agents trained on
the learned reward (``recipes/reward_transfer.py``).

Structure after TorchRL's ``sota-implementations/dqn``: a ``Collector`` runs an epsilon-greedy
``QValueActor`` on in-process vectorised envs, frames go to a ``TensorDictReplayBuffer(LazyTensorStorage)``,
``DQNLoss`` (double DQN, Huber) is optimised with Adam and a ``SoftUpdate`` target network. Every
``eval_interval_frames`` the greedy policy is scored by ``score(actor)`` and the best weights are kept
(training stops once ``stop_score`` is reached). The score is the caller's: the env's true return for
an expert, the return under the learned reward for reward transfer (the true reward is never seen there).

Not :func:`~torchrl_qvirl.trainers.loop.run_loop`: DQN's step is a collector batch followed by several
updates and an epsilon schedule, TorchRL's own loop shape; the experts are trained once and committed.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, SoftUpdate
from tqdm.auto import tqdm

from torchrl_qvirl.envs.classic_control import make_classic_env
from torchrl_qvirl.experts.classic import make_expert_policy

__all__ = ["DQNConfig", "train_dqn"]


@dataclass
class DQNConfig:
    """DQN hyper-parameters (defaults: the CartPole-v1 preset of ``recipes/config/train_expert.yaml``)."""

    total_frames: int = 100_000
    frames_per_batch: int = 256
    num_envs: int = 16
    init_random_frames: int = 1_024
    eps_start: float = 1.0
    eps_end: float = 0.04
    annealing_frames: int = 8_000
    lr: float = 2.3e-3
    batch_size: int = 64
    buffer_size: int = 100_000
    gamma: float = 0.99
    tau: float = 0.1
    updates_per_frame: float = 0.5
    max_grad_norm: float = 10.0
    loss_function: str = "smooth_l1"
    double_dqn: bool = True
    num_cells: Sequence[int] = (256, 256)
    activation: str = "relu"
    eval_interval_frames: int = 5_000
    stop_score: float | None = None

    def __post_init__(self):
        if self.frames_per_batch % self.num_envs:
            raise ValueError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})")
        for name in ("total_frames", "frames_per_batch", "num_envs", "batch_size", "buffer_size", "eval_interval_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")


def train_dqn(
    env_name: str,
    cfg: DQNConfig,
    score: Callable[[torch.nn.Module], float],
    *,
    seed: int = 0,
    reward_transform=None,
    progress: bool = True,
    logger=None,
    desc: str | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train a DQN agent; return the greedy actor with the best-scoring weights and the run's record.

    ``reward_transform`` (e.g. :class:`~torchrl_qvirl.envs.QVIRLReward`) replaces the env's reward for
    training (:func:`~torchrl_qvirl.envs.make_classic_env`); ``score(actor)`` is called every
    ``eval_interval_frames`` on the greedy actor (in eval mode) and at the end.

    Returns ``(actor, {"history", "frames", "updates", "selected_at_frames", "best_score",
    "stopped_early", "train_seconds", "score_seconds"})``.
    """
    torch.manual_seed(seed)
    actor = make_expert_policy(env_name, num_cells=cfg.num_cells, activation=cfg.activation)
    greedy = EGreedyModule(actor.spec["action"], eps_init=cfg.eps_start, eps_end=cfg.eps_end,
                           annealing_num_steps=int(cfg.annealing_frames))
    loss_module = DQNLoss(actor, loss_function=cfg.loss_function, delay_value=True,
                          double_dqn=bool(cfg.double_dqn), action_space="categorical")
    loss_module.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss_module, tau=cfg.tau)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg.buffer_size)), batch_size=int(cfg.batch_size))
    collector = Collector(
        lambda: make_classic_env(env_name, seed=seed, num_envs=int(cfg.num_envs), reward_transform=reward_transform),
        TensorDictSequential(actor, greedy),
        frames_per_batch=int(cfg.frames_per_batch),
        total_frames=int(cfg.total_frames),
        init_random_frames=int(cfg.init_random_frames),
        device="cpu",
        auto_register_policy_transforms=False,  # an MLP Q-actor needs no InitTracker
    )
    updates_per_batch = max(1, round(float(cfg.updates_per_frame) * int(cfg.frames_per_batch)))
    stop = float(cfg.stop_score) if cfg.stop_score is not None else float("inf")
    best = {"score": -float("inf"), "frames": 0, "state_dict": copy.deepcopy(actor.state_dict())}
    history: list[dict] = []
    frames, updates, next_eval, score_seconds = 0, 0, int(cfg.eval_interval_frames), 0.0
    t0 = time.perf_counter()
    pbar = tqdm(total=int(cfg.total_frames), desc=desc or env_name, mininterval=5.0, disable=not progress)

    def evaluate() -> float:
        nonlocal score_seconds
        start = time.perf_counter()
        actor.eval()
        value = float(score(actor))
        actor.train()
        score_seconds += time.perf_counter() - start
        history.append({"frames": frames, "updates": updates, "score": value, "wall_s": round(time.perf_counter() - t0, 1)})
        if value > best["score"]:
            best.update(score=value, frames=frames, state_dict=copy.deepcopy(actor.state_dict()))
        if progress:
            tqdm.write(f"[{desc or env_name}] frames {frames} score {value:.2f} (best {best['score']:.2f} @ {best['frames']}) "
                       f"eps {greedy.eps.item():.3f}")
        if logger is not None:
            logger.log_scalar("eval/score", value, step=frames)
        return value

    stopped_early = False
    try:
        for data in collector:
            n = data.numel()
            frames += n
            pbar.update(n)
            buffer.extend(data.reshape(-1))
            if frames >= int(cfg.init_random_frames):
                for _ in range(updates_per_batch):
                    loss = loss_module(buffer.sample())["loss"]
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.max_grad_norm)
                    optimizer.step()
                    target_updater.step()
                    updates += 1
            greedy.step(n)
            collector.update_policy_weights_()
            if frames >= next_eval:
                next_eval += int(cfg.eval_interval_frames)
                if evaluate() >= stop:
                    stopped_early = True
                    break
        if not stopped_early and (not history or history[-1]["frames"] != frames):
            evaluate()
    finally:
        pbar.close()
        collector.shutdown()
    actor.load_state_dict(best["state_dict"])
    actor.eval()
    return actor, {
        "history": history, "frames": frames, "updates": updates, "selected_at_frames": best["frames"],
        "best_score": best["score"], "stopped_early": stopped_early,
        "train_seconds": time.perf_counter() - t0, "score_seconds": score_seconds,
    }
