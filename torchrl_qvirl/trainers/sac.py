"""SAC on a MuJoCo task, for the experts of Table 1 (``recipes/train_expert.py``), or on any continuous-action
env given as a factory (``create_env=``; e.g. a Safety Gymnasium task whose reward is QVIRL's posterior,
``recipes/safety_reward_sac.py``).

TorchRL's ``SACLoss`` (two Q-networks over concat(s, a), their Polyak targets, the entropy temperature
auto-tuned to −dim(A)), one Adam over all of it, a ``TensorDictReplayBuffer(LazyTensorStorage)``, random
actions for the first ``init_random_frames``; the steps run in the library's off-policy loop
(:func:`~torchrl_qvirl.trainers.off_policy.run_off_policy`), so a run checkpoints and resumes: an expert
trains for hours here (~35 SAC updates/s for 256×256 on one core), over several resumed processes.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import MLP
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_qvirl.data.demonstrations import save_demonstrations, transitions_to_pool
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.experts.mujoco import make_sac_actor, save_sac_expert
from torchrl_qvirl.modules.action_box import action_box
from torchrl_qvirl.modules.policy import make_posterior_policy
from torchrl_qvirl.record.atomic import atomic_write_json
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
    snapshot_score: float | None = None   # the first evaluation at or above it saves the policy and the replay (D4RL's medium / medium-replay)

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
    snapshot_dir: str | Path | None = None,
    create_env: Callable[[int], EnvBase] | None = None,
    postproc: Callable | None = None,
    on_best: Callable[[torch.nn.Module, dict], None] | None = None,
    desc: str | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train a SAC agent on ``env_name``; return the actor with the best-scoring weights (``score(actor)``
    every ``eval_interval_frames``) and the run's record (see :func:`run_off_policy`).

    ``env_name`` is a MuJoCo task of Table 1 (:func:`~torchrl_qvirl.envs.make_mujoco_env`) unless
    ``create_env(seed)`` builds the env (any env with an ``"observation"`` vector and a box action spec,
    transforms included, e.g. a :class:`~torchrl_qvirl.envs.QVIRLReward` that replaces its reward); then
    ``env_name`` only names the run, and the actor is :func:`~torchrl_qvirl.modules.make_posterior_policy`
    (the library's TanhNormal actor) of ``cfg.num_cells``.
    ``postproc`` rewrites each collected batch before it is stored (see :func:`run_off_policy`), e.g. a
    :class:`~torchrl_qvirl.envs.QVIRLReward` that replaces the reward of 1000 transitions in one call.
    ``on_best(actor, record)`` runs after each new best score (see :func:`run_off_policy`): the expert recipe
    writes the best policy so far with it, so an expert trained over many processes is never only in a checkpoint.

    With ``snapshot_dir`` and ``cfg.snapshot_score``: the first evaluation scoring at or above it writes
    ``snapshot_dir/policy.pt`` (the policy then: D4RL's "medium" policy), ``snapshot_dir/replay`` (the
    replay buffer's complete trajectories then, a demonstration pool: "medium-replay") and
    ``snapshot_dir/snapshot.json`` (frames, score); once written it is kept (a resumed run does not redo it).
    """
    snapshot_dir = Path(snapshot_dir) if snapshot_dir is not None else None
    if snapshot_dir is not None and cfg.snapshot_score is None:
        raise ValueError("snapshot_dir needs cfg.snapshot_score (the score at which to take the snapshot)")
    torch.manual_seed(seed)
    if create_env is None:
        info = check_mujoco_env_name(env_name)
        obs_dim, action_dim = info.obs_dim, info.action_dim
        actor = make_sac_actor(env_name, num_cells=cfg.num_cells)
        create_env = lambda s: make_mujoco_env(env_name, seed=s)  # noqa: E731
    else:
        if snapshot_dir is not None:
            raise ValueError("snapshot_dir (D4RL's medium data) is for the MuJoCo tasks, not create_env=")
        probe = create_env(seed)
        obs = probe.observation_spec.get("observation", None)
        if obs is None or len(obs.shape) != 1:
            raise ValueError(f"{env_name}: SAC needs an 'observation' vector, got {None if obs is None else tuple(obs.shape)}")
        try:
            action_dim = action_box(probe.action_spec)[0].numel()
        except TypeError as err:
            raise ValueError(f"{env_name}: SAC needs a box action: {err}") from None
        obs_dim = int(obs.shape[0])
        actor = make_posterior_policy(obs_dim, probe.action_spec, num_cells=cfg.num_cells)
        probe.close()
    qvalue = TensorDictModule(_QValue(obs_dim, action_dim, cfg.num_cells),
                              in_keys=["observation", "action"], out_keys=["state_action_value"])
    loss_module = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", delay_qvalue=True,
                          action_spec=actor.spec["action"])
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

    def scored(policy) -> float:
        value = float(score(policy))
        if snapshot_dir is not None and value >= cfg.snapshot_score and not (snapshot_dir / "snapshot.json").exists():
            _snapshot(snapshot_dir, env_name, policy, buffer, cfg, value)
        return value

    return run_off_policy(
        create_env=create_env, explore_policy=actor, actor=actor, postproc=postproc,
        update_step=update_step, buffer=buffer, stateful={"loss": loss_module, "optimizer": optimizer}, score=scored,
        total_frames=int(cfg.total_frames), frames_per_batch=int(cfg.frames_per_batch),
        init_random_frames=int(cfg.init_random_frames),
        updates_per_batch=max(1, round(float(cfg.utd_ratio) * int(cfg.frames_per_batch))),
        eval_interval_frames=int(cfg.eval_interval_frames), stop_score=cfg.stop_score, seed=seed,
        on_best=on_best, checkpoint=checkpoint, progress=progress, logger=logger, desc=desc or f"SAC {env_name}",
    )


def _snapshot(folder: Path, env_name: str, policy, buffer: TensorDictReplayBuffer, cfg: SACConfig, value: float) -> None:
    """The policy, the replay's complete trajectories and a note, each written atomically (note last)."""
    env = make_mujoco_env(env_name)
    n = len(buffer)
    save_sac_expert(policy, folder / "policy.pt", {"env_name": env_name, "num_cells": list(cfg.num_cells),
                                                   "score": value, "frames": n})
    pool = transitions_to_pool(buffer[:n])
    save_demonstrations(pool, folder / "replay", observation_spec=env.observation_spec["observation"],
                        action_spec=env.action_spec)
    atomic_write_json(folder / "snapshot.json", {"env_name": env_name, "score": value, "frames": n,
                                                 "replay_transitions": pool.batch_size[0]})
