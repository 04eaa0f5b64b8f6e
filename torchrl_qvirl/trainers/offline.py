"""Strictly-batch training of QVIRL and the baselines (BC, AVRIL) for K seeds at once (App. B.1).

Each member k has its own demonstrations (its own draw of trajectories) and network initialisation;
the K members' batches come from one :class:`~torchrl_qvirl.data.MemberReplay` draw and the K updates
run as one vmapped step (:class:`VmappedLoss`).
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl_qvirl.objectives import BCLoss

from torchrl_qvirl.data.member_replay import MemberReplay
from torchrl_qvirl.modules.actor import QVIRLActor
from torchrl_qvirl.modules.baselines import greedy_actor, make_avril_networks, make_bc_network
from torchrl_qvirl.modules.encoder import QVIRLEncoder
from torchrl_qvirl.objectives.avril import AVRILLoss, add_next_action
from torchrl_qvirl.objectives.qvirl import QVIRLLoss
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.ensemble import VmappedLoss
from torchrl_qvirl.trainers.held_out import HeldOutSelection
from torchrl_qvirl.trainers.loop import run_loop
from torchrl_qvirl.trainers.update import make_update

__all__ = ["OfflineConfig", "make_offline_loss", "train_offline", "apprentice_actor", "METHODS"]

METHODS = ("qvirl", "avril", "bc")
Method = Literal["qvirl", "avril", "bc"]


@dataclass
class OfflineConfig:
    """Hyper-parameters (defaults: the paper's classic-control settings, App. C.2)."""

    iterations: int = 200_000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-3
    num_cells: tuple[int, ...] = (64, 64)
    activation: str = "elu"
    embedding_dim: int = 4
    alpha: float = 1.0
    gamma: float = 0.99
    prior_scale: float = 1.0
    avril_gamma: float = 1.0
    avril_lambda: float = 1.0
    avril_lr: float | None = None  # None: lr
    compile: bool = False          # torch.compile the whole update (make_update); traced whole for one member only


def make_offline_loss(method: Method, obs_dim: int, num_actions: int, cfg: OfflineConfig, num_expert: int) -> nn.Module:
    """The loss module of ``method`` with fresh networks."""
    if method == "qvirl":
        encoder = QVIRLEncoder.mlp(obs_dim, num_actions, embedding_dim=cfg.embedding_dim,
                                   num_cells=cfg.num_cells, activation=cfg.activation)
        return QVIRLLoss(encoder, alpha=cfg.alpha, gamma=cfg.gamma, prior_loc=0.0,
                         prior_scale=cfg.prior_scale, num_expert=num_expert)
    if method == "avril":
        q_net, r_net = make_avril_networks(obs_dim, num_actions, num_cells=cfg.num_cells, activation=cfg.activation)
        return AVRILLoss(q_net, r_net, gamma=cfg.avril_gamma, lambda_td=cfg.avril_lambda, prior_scale=cfg.prior_scale)
    if method == "bc":
        return BCLoss(make_bc_network(obs_dim, num_actions, num_cells=cfg.num_cells, activation=cfg.activation),
                      loss_function="cross_entropy")
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def apprentice_actor(method: Method, loss: nn.Module, *, mode: str = "mean", spec=None, **actor_kwargs) -> nn.Module:
    """The greedy apprentice of a trained loss module: QVIRL's :class:`QVIRLActor` (``mode``
    mean/lcb/quantile/cvar), argmax of AVRIL's Q-network, argmax of BC's logits."""
    name = {"qvirl": "encoder_network", "avril": "q_network", "bc": "actor_network"}[method]
    network = copy.deepcopy(getattr(loss, name))
    getattr(loss, f"{name}_params").detach().clone().to_module(network)
    if method == "qvirl":
        return QVIRLActor(network, mode=mode, spec=spec, **actor_kwargs)
    return greedy_actor(network, spec=spec)


def train_offline(
    method: Method,
    demonstrations: Sequence[TensorDictBase],
    obs_dim: int,
    num_actions: int,
    cfg: OfflineConfig,
    *,
    seed: int = 0,
    progress: bool = True,
    log_every: int = 1000,
    checkpoint: Checkpointer | None = None,
    held_out: Sequence[TensorDictBase] | None = None,
    held_out_every: int = 10_000,
) -> tuple[list[nn.Module], dict]:
    """Train one member per demonstration set with one vmapped update per iteration (K = 1: the plain loss)
    (:func:`~torchrl_qvirl.trainers.loop.run_loop`; ``checkpoint`` saves and resumes the members,
    the optimiser, every replay and the RNGs).

    With ``held_out`` (one demonstration set per member, disjoint from its training set), every
    ``held_out_every`` steps and after the last, a :class:`~torchrl_qvirl.trainers.HeldOutSelection` scores each
    member's greedy apprentice on its held-out set and keeps its parameters at the best score.

    Returns the K trained loss modules and ``{"seconds", "iterations_per_second", "history", "resumed_from"}``;
    with ``held_out`` also ``"held_out"``: ``{"members"`` (the K members at their best length), ``"best_step"``,
    ``"best_accuracy"``, ``"curve"`` (``[step, [K accuracies]]``)``}``.
    """
    if len(demonstrations) == 0:
        raise ValueError("train_offline needs at least one demonstration set")
    if held_out is not None and len(held_out) != len(demonstrations):
        raise ValueError(f"held_out needs one set per member: {len(held_out)} for {len(demonstrations)} members")
    torch.manual_seed(seed)
    demos = [add_next_action(d.clone()) if method == "avril" else d for d in demonstrations]
    losses = [make_offline_loss(method, obs_dim, num_actions, cfg, d.batch_size[0]) for d in demos]
    replay = MemberReplay(demos, batch_size=cfg.batch_size, seed=seed)
    # K = 1: the plain loss (28 % faster a step than a vmap of one, and torch.compile traces it
    # whole, where VmappedLoss breaks the graph: results/train_speed.md)
    module = VmappedLoss(losses) if len(losses) > 1 else losses[0]
    params = module.params.values(True, True) if len(losses) > 1 else module.parameters()
    lr = cfg.avril_lr if (method == "avril" and cfg.avril_lr) else cfg.lr
    optimizer = torch.optim.Adam(params, lr=lr, weight_decay=cfg.weight_decay)
    update = make_update(module, optimizer, compile=cfg.compile)

    def sample():
        batch = replay.sample() if len(losses) > 1 else replay.sample()[0]
        return batch if method == "qvirl" else batch.get("expert")

    stateful = {"loss": module, "optimizer": optimizer, "replay": replay}
    selection = None
    if held_out is not None:
        selection = HeldOutSelection(module, held_out, partial(apprentice_actor, method))
        stateful["held_out"] = selection
    stats = run_loop(update, sample, cfg.iterations, stateful=stateful, checkpoint=checkpoint,
                     summarise=lambda it, out, extra: {k: v.detach().mean().item() for k, v in out.items()},
                     log_every=log_every, progress=progress, desc=f"{method} x{len(demos)}",
                     evaluate=selection, evaluate_every=held_out_every if selection is not None else None)
    seconds = stats["seconds"]
    members = [module.member(k) for k in range(len(demos))] if len(losses) > 1 else [module]
    return members, {
        "seconds": seconds,
        "iterations_per_second": (cfg.iterations - (stats["resumed_from"] or 0)) / seconds,
        "history": stats["history"],
        "resumed_from": stats["resumed_from"],
        **({"held_out": {"members": selection.best_members(), "best_step": list(selection.best_step),
                         "best_accuracy": list(selection.best_accuracy),
                         "curve": [[row["iteration"], row["held_out_accuracy"]] for row in stats["evaluations"]]}}
           if selection is not None else {}),
    }
