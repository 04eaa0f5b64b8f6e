"""DQN on a classic-control env, for the experts (``recipes/train_expert.py``) and for agents trained on
the learned reward (``recipes/reward_transfer.py``).

Structure after TorchRL's ``sota-implementations/dqn``: a ``Collector`` runs an epsilon-greedy
``QValueActor`` on in-process vectorised envs, frames go to a ``TensorDictReplayBuffer(LazyTensorStorage)``,
``DQNLoss`` (double DQN, Huber) is optimised with Adam and a ``SoftUpdate`` target network. Every
``eval_interval_frames`` the greedy policy is scored by ``score(actor)`` and the best weights are kept
(training stops once ``stop_score`` is reached). The score is the caller's: the env's true return for
an expert, the return under the learned reward for reward transfer (the true reward is never seen there).

The steps run in the library's one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`), so a run
checkpoints and resumes (``checkpoint=``) like the QVIRL trainers.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_qvirl.envs.classic_control import make_classic_env
from torchrl_qvirl.experts.classic import make_expert_policy
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.off_policy import run_off_policy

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
    checkpoint: Checkpointer | None = None,
    on_best: Callable[[torch.nn.Module, dict], None] | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train a DQN agent; return the greedy actor with the best-scoring weights and the run's record.

    ``reward_transform`` (e.g. :class:`~torchrl_qvirl.envs.QVIRLReward`) replaces the env's reward for
    training (:func:`~torchrl_qvirl.envs.make_classic_env`); ``score(actor)`` is called every
    ``eval_interval_frames`` on the greedy actor (in eval mode) and at the end; ``on_best(actor, record)`` after
    each new best score (see :func:`~torchrl_qvirl.trainers.off_policy.run_off_policy`).

    Through :func:`~torchrl_qvirl.trainers.off_policy.run_off_policy` (the library's one loop): a
    collector batch of ``frames_per_batch`` frames comes before every ``updates_per_frame ·
    frames_per_batch`` updates, then the epsilon schedule steps. ``checkpoint`` saves the Q-network,
    its target, the optimiser, the replay buffer, the epsilon schedule, the scores and the best weights.

    Returns ``(actor, {"history", "frames", "updates", "selected_at_frames", "best_score",
    "stopped_early", "train_seconds", "score_seconds", "resumed_from"})``.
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

    def update_step(batch):
        out = loss_module(batch)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.max_grad_norm)
        optimizer.step()
        target_updater.step()
        return out.select("loss")

    return run_off_policy(
        create_env=lambda s: make_classic_env(env_name, seed=s, num_envs=int(cfg.num_envs), reward_transform=reward_transform),
        explore_policy=TensorDictSequential(actor, greedy), actor=actor, update_step=update_step, buffer=buffer,
        stateful={"loss": loss_module, "optimizer": optimizer, "egreedy": greedy}, score=score,
        total_frames=int(cfg.total_frames), frames_per_batch=int(cfg.frames_per_batch),
        init_random_frames=int(cfg.init_random_frames),
        updates_per_batch=max(1, round(float(cfg.updates_per_frame) * int(cfg.frames_per_batch))),
        eval_interval_frames=int(cfg.eval_interval_frames), stop_score=cfg.stop_score, seed=seed,
        after_batch=greedy.step, on_best=on_best, checkpoint=checkpoint, progress=progress, logger=logger, desc=desc or env_name,
    )
