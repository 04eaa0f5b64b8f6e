"""Online QVIRL (App. B.2, Sec. 4.3): the KL term also runs on transitions collected by the current
apprentice and Gaussian perturbations of it; those transitions never enter the likelihood."""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import AdditiveGaussianModule
from tqdm.auto import tqdm

from torchrl_qvirl.data.demonstrations import REQUIRED_KEYS
from torchrl_qvirl.data.replay import QVIRLReplay
from torchrl_qvirl.trainers.update import make_update, sum_losses

__all__ = ["OnlineConfig", "train_online", "train_steps", "exploration_policy", "sum_losses"]  # sum_losses: re-export

_TRANSITION_KEYS = [k for k in REQUIRED_KEYS if k not in ("traj_id", "step")]


@dataclass
class OnlineConfig:
    """Online QVIRL settings (paper Safety Gymnasium settings where it gives them, App. C.2)."""

    iterations: int = 200_000
    lr: float = 1e-3
    weight_decay: float = 1e-3
    collect_every: int = 2000      # gradient steps between two collections
    frames_per_collect: int = 1000  # env steps per collection (one Safety Gymnasium episode)
    action_noise: float = 0.3      # std of the Gaussian perturbation of the apprentice's action
    log_every: int = 500
    num_envs: int = 1              # >1: collect from a TorchRL SerialEnv of that many envs
    seed: int | None = None        # seeds the collector's env(s); None leaves them unseeded
    policy_lr: float = 3e-4        # Adam lr of the apprentice policies' losses (policy_losses=)
    compile: bool = False          # torch.compile the whole update (make_update); measured: no gain on CPU


def train_steps(loss: torch.nn.Module, sample, iterations: int, *, lr: float = 1e-3, weight_decay: float = 0.0,
                logger=None, prefix: str = "train", log_every: int = 500, progress: bool = True,
                compile: bool = False) -> dict:
    """``iterations`` Adam steps on ``sum_losses(loss(sample()))`` (offline: BC, AVRIL, strictly-batch
    QVIRL without vmap; ``compile``: see :func:`make_update`). Returns ``{"seconds", "history"}``; logs
    ``<prefix>/<key>`` every ``log_every``."""
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr, weight_decay=weight_decay)
    update = make_update(loss, optimizer, compile=compile)
    history, start = [], time.perf_counter()
    for it in tqdm(range(iterations), desc=prefix, disable=not progress, mininterval=2):
        out, _ = update(sample())
        if it % log_every == 0 or it == iterations - 1:
            row = {"iteration": it, **{k: v.item() for k, v in out.items()}}
            history.append(row)
            if logger is not None:
                for k, v in row.items():
                    if k != "iteration":
                        logger.log_scalar(f"{prefix}/{k}", v, step=it)
    return {"seconds": time.perf_counter() - start, "history": history}


def exploration_policy(actor, action_spec, sigma: float):
    """The apprentice followed by a fixed-σ Gaussian action perturbation (projected onto the spec);
    σ = 0: the apprentice alone (a probabilistic actor then explores with its own random mode)."""
    if sigma < 0:
        raise ValueError(f"action noise must be >= 0, got {sigma}")
    if sigma == 0:
        return actor
    noise = AdditiveGaussianModule(action_spec, sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1, safe=True)
    return TensorDictSequential(actor, noise)


def train_online(
    loss: torch.nn.Module,
    replay: QVIRLReplay,
    make_env,
    actor,
    cfg: OnlineConfig,
    *,
    logger=None,
    progress: bool = True,
    prefix: str = "train",
    policy_losses: dict | None = None,
) -> dict:
    """Alternate ``cfg.collect_every`` Adam steps on ``loss(replay.sample())`` with one collection of
    ``cfg.frames_per_collect`` frames by the perturbed apprentice (a TorchRL :class:`Collector`, over
    a ``SerialEnv`` of ``cfg.num_envs`` envs when > 1, each env's frames kept in time order, run
    under ``ExplorationType.RANDOM``) into the replay's online storage.

    ``policy_losses`` (name → loss, e.g. :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss` per κ)
    train apprentice policies on the same sampled batch: one backward of the summed ``loss_*`` terms,
    one Adam with the posterior's parameters at ``cfg.lr`` and the policies' at ``cfg.policy_lr``
    (no weight decay). Their diagnostics are logged as ``<prefix>/<name>/<key>``.
    Returns ``{"seconds", "history", "online_frames"}``."""
    if "online" not in replay.sources:
        raise ValueError("train_online needs a QVIRLReplay with an online storage (online_capacity > 0)")
    if cfg.num_envs < 1 or cfg.frames_per_collect % cfg.num_envs:
        raise ValueError(f"frames_per_collect={cfg.frames_per_collect} must be a positive multiple of num_envs={cfg.num_envs}")
    env = make_env()
    policy = exploration_policy(actor, env.action_spec, cfg.action_noise)
    env.close()
    def create_env():  # seeded before the collector's first reset, so no frame mixes two states
        env = make_env() if cfg.num_envs == 1 else SerialEnv(cfg.num_envs, make_env)
        if cfg.seed is not None:
            env.set_seed(cfg.seed)
        return env

    collector = Collector(create_env, policy, frames_per_batch=cfg.frames_per_collect, total_frames=-1,
                          exploration_type=ExplorationType.RANDOM)
    batches = iter(collector)
    policy_losses = dict(policy_losses or {})
    groups = [{"params": list(loss.parameters()), "lr": cfg.lr, "weight_decay": cfg.weight_decay}]
    groups += [{"params": list(p.parameters()), "lr": cfg.policy_lr, "weight_decay": 0.0} for p in policy_losses.values()]
    optimizer = torch.optim.Adam(groups)
    update = make_update(loss, optimizer, extra_losses=policy_losses, compile=cfg.compile)
    history, frames = [], 0
    start = time.perf_counter()
    try:
        for it in tqdm(range(cfg.iterations), desc=f"{prefix} (online)", disable=not progress, mininterval=2):
            if it % cfg.collect_every == 0:
                with torch.no_grad():
                    data = next(batches)
                replay.extend_online(data.reshape(-1).select(*_TRANSITION_KEYS))
                frames += data.numel()
            out, policy_outs = update(replay.sample())
            if it % cfg.log_every == 0 or it == cfg.iterations - 1:
                row = {"iteration": it, "online_frames": frames, **{k: v.item() for k, v in out.items()}}
                row |= {f"{name}/{k}": v.item() for name, p_out in policy_outs.items() for k, v in p_out.items()}
                history.append(row)
                if logger is not None:
                    for k, v in row.items():
                        if k != "iteration":
                            logger.log_scalar(f"{prefix}/{k}", v, step=it)
    finally:
        collector.shutdown()
    return {"seconds": time.perf_counter() - start, "history": history, "online_frames": frames}
