"""SAC on a MuJoCo task, for the experts of Table 1 (``recipes/train_expert.py``).

TorchRL's ``SACLoss`` (two Q-networks over concat(s, a), their Polyak targets, the entropy temperature
auto-tuned to −dim(A)), one Adam over all of it, a ``TensorDictReplayBuffer(LazyTensorStorage)``, random
actions for the first ``init_random_frames``; the steps run in the library's off-policy loop
(:func:`~torchrl_qvirl.trainers.off_policy.run_off_policy`), so a run checkpoints and resumes: an expert
trains for hours here (~35 SAC updates/s for 256×256 on one core), over several sittings.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.experts.mujoco import make_sac_actor
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.off_policy import run_off_policy

__all__ = ["SACConfig", "train_sac"]


@dataclass
class SACConfig:
    """SAC hyper-parameters (defaults: the usual MuJoCo settings, as TorchRL's sota SAC config)."""

    total_frames: int = 1_000_000
    frames_per_batch: int = 1000
    init_random_frames: int = 10_000
    utd_ratio: float = 1.0            # gradient updates per collected frame
    lr: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 1_000_000
    gamma: float = 0.99
    tau: float = 0.005
    num_cells: Sequence[int] = (256, 256)
    eval_interval_frames: int = 10_000
    stop_score: float | None = None

    def __post_init__(self):
        for name in ("total_frames", "frames_per_batch", "batch_size", "buffer_size", "eval_interval_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.utd_ratio <= 0:
            raise ValueError(f"utd_ratio must be > 0, got {self.utd_ratio}")


class _QValue(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, num_cells):
        super().__init__()
        self.net = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(num_cells), activation_class=nn.ReLU)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, action], -1))


def train_sac(
    env_name: str,
    cfg: SACConfig,
    score: Callable[[torch.nn.Module], float],
    *,
    seed: int = 0,
    progress: bool = True,
    logger=None,
    checkpoint: Checkpointer | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train a SAC agent on ``env_name``; return the actor with the best-scoring weights (``score(actor)``
    every ``eval_interval_frames``) and the run's record (see :func:`run_off_policy`)."""
    info = check_mujoco_env_name(env_name)
    torch.manual_seed(seed)
    actor = make_sac_actor(env_name, num_cells=cfg.num_cells)
    qvalue = TensorDictModule(_QValue(info.obs_dim, info.action_dim, cfg.num_cells),
                              in_keys=["observation", "action"], out_keys=["state_action_value"])
    loss_module = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", delay_qvalue=True,
                          action_spec=actor.spec["action"] if "action" in actor.spec.keys() else actor.spec)
    loss_module.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss_module, tau=cfg.tau)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg.buffer_size)), batch_size=int(cfg.batch_size))

    def update_step(batch):
        out = loss_module(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        target_updater.step()
        return out.select("loss_actor", "loss_qvalue", "loss_alpha").set("loss", total.detach())

    return run_off_policy(
        create_env=lambda s: make_mujoco_env(env_name, seed=s), explore_policy=actor, actor=actor,
        update_step=update_step, buffer=buffer, stateful={"loss": loss_module, "optimizer": optimizer}, score=score,
        total_frames=int(cfg.total_frames), frames_per_batch=int(cfg.frames_per_batch),
        init_random_frames=int(cfg.init_random_frames),
        updates_per_batch=max(1, round(float(cfg.utd_ratio) * int(cfg.frames_per_batch))),
        eval_interval_frames=int(cfg.eval_interval_frames), stop_score=cfg.stop_score, seed=seed,
        checkpoint=checkpoint, progress=progress, logger=logger, desc=f"SAC {env_name}",
    )
