"""Factories of recipes/safety_online.py (TorchRL sota-implementations style: the script stays short)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from torchrl.objectives import BCLoss
from tqdm.auto import tqdm

from torchrl_qvirl import QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay, collect_demonstrations, load_demonstrations, save_demonstrations
from torchrl_qvirl.data.safety_experts import make_safety_expert
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
from torchrl_qvirl.modules.baselines import make_continuous_bc_actor


def safety_demonstrations(cfg):
    """The zero-cost expert pool of cfg.env.name: loaded from cfg.demos.dir/<task> when it holds
    enough trajectories, else rolled out with the privileged scripted expert and saved there."""
    name = cfg.env.name
    spec = check_safety_task_name(name)
    env = make_safety_env(name)
    path = Path(cfg.demos.dir) / name
    stats_path = path.parent / f"{name}.json"
    if path.exists() and stats_path.exists():
        stats = json.loads(stats_path.read_text())
        if stats["num_trajectories"] >= cfg.demos.num_trajectories and stats["seed"] == cfg.demos.seed:
            pool = load_demonstrations(path, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
            return pool, stats
    expert = make_safety_expert(env, name)
    pool, stats = collect_demonstrations(
        lambda: env, expert, cfg.demos.num_trajectories, seed=cfg.demos.seed, max_steps=spec.max_episode_steps,
        keep=lambda r: float(r["next", "cost"].sum()) == 0.0, extra_keys=(("next", "cost"),), progress=cfg.progress,
    )
    if path.exists():
        shutil.rmtree(path)
    save_demonstrations(pool, path, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    stats |= {"task": name, "seed": cfg.demos.seed, "transitions": pool.batch_size[0], "expert": "privileged scripted"}
    stats_path.write_text(json.dumps(stats, indent=1))
    return pool, stats


def make_qvirl(cfg, action_spec, demos):
    """Encoder, loss, replay (expert + online storage) and the two apprentices (mean, RA)."""
    spec = check_safety_task_name(cfg.env.name)
    encoder = QVIRLEncoder.mlp(spec.obs_dim, None, action_dim=spec.action_dim, embedding_dim=cfg.model.embedding_dim,
                               num_cells=tuple(cfg.model.num_cells), activation=cfg.model.activation)
    loss = QVIRLLoss(encoder, alpha=cfg.loss.alpha, gamma=cfg.loss.gamma, prior_loc=0.0, prior_scale=cfg.loss.prior_scale,
                     num_expert=demos.batch_size[0], action_spec=action_spec,
                     num_contrast_actions=cfg.loss.num_contrast_actions)
    p = cfg.train.expert_kl_proportion
    replay = QVIRLReplay(demos, online_capacity=cfg.train.online_capacity, batch_size=cfg.train.batch_size,
                         kl_batch_size=cfg.train.kl_batch_size, proportions={"expert": p, "online": 1.0 - p},
                         seed=cfg.seed)
    actors = {
        "QVIRL-mean": QVIRLActor(encoder, mode="mean", spec=action_spec, num_candidates=cfg.actor.num_candidates),
        "QVIRL-RA": QVIRLActor(encoder, mode="quantile", quantile=cfg.actor.quantile, spec=action_spec,
                               num_candidates=cfg.actor.num_candidates),
    }
    return loss, replay, actors


def train_bc(cfg, action_spec, demos, logger=None):
    """Behavioural cloning with TorchRL's BCLoss (deterministic actor, L2), on the demonstrations only."""
    spec = check_safety_task_name(cfg.env.name)
    actor = make_continuous_bc_actor(spec.obs_dim, action_spec, num_cells=tuple(cfg.model.num_cells),
                                     activation=cfg.model.activation)
    loss = BCLoss(actor, loss_function="l2")
    replay = QVIRLReplay(demos, batch_size=cfg.train.batch_size, seed=cfg.seed + 1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.bc.lr, weight_decay=cfg.train.weight_decay)
    for it in tqdm(range(cfg.bc.iterations), desc="BC", disable=not cfg.progress, mininterval=2):
        out = loss(replay.expert.sample(cfg.train.batch_size))
        optimizer.zero_grad(set_to_none=True)
        out["loss_bc"].backward()
        optimizer.step()
        if logger is not None and it % 500 == 0:
            logger.log_scalar("bc/loss_bc", out["loss_bc"].item(), step=it)
    return actor
