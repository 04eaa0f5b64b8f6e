"""Offline RL on a relabelled dataset: TorchRL's :class:`~torchrl.objectives.IQLLoss` for K members at once.

The protocol of Lyu et al. 2024 (SEABO), which the paper follows for Table 1: a reward model labels the
dataset's transitions and IQL (Kostrikov et al. 2022) learns the policy offline. A member is one (reward
labelling, seed) pair: its own networks, its own reward column of the shared dataset
(:class:`~torchrl_qvirl.data.RelabelledReplay`), its own batches. K members train as one
:class:`~torchrl_qvirl.trainers.ensemble.VmappedLoss` step (K = 1: the plain loss), in the library's
one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`: checkpoint, resume, periodic evaluation).

Settings (:class:`IQLConfig`): SEABO's / IQL's D4RL locomotion ones: 2×256 ReLU networks, Adam 3e-4, batch
256, γ 0.99, Polyak τ 0.005, temperature 3, expectile 0.7, the actor's learning rate on a cosine schedule
over the run; the actor is TorchRL's TanhNormal :class:`~torchrl.modules.ProbabilisticActor`, trained by
IQLLoss's advantage-weighted log-likelihood (weights clipped at 100), deterministic (tanh of the mean)
at evaluation.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.modules import MLP, ValueOperator
from tensordict.nn import TensorDictParams
from torchrl.objectives import IQLLoss, SoftUpdate

from torchrl_qvirl.data.relabelled_replay import RelabelledReplay
from torchrl_qvirl.modules.normalization import InputStandardizer
from torchrl_qvirl.modules.policy import make_posterior_policy
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.ensemble import VmappedLoss
from torchrl_qvirl.trainers.loop import run_loop
from torchrl_qvirl.trainers.update import sum_losses

__all__ = ["IQLConfig", "make_iql_loss", "make_iql_members", "make_iql_update", "polyak_update_", "train_iql",
           "iql_member_actor"]

#: IQLLoss's parameter groups, in the order of the optimiser's groups (the actor's learning rate is scheduled).
PARAM_GROUPS = ("actor_network_params", "qvalue_network_params", "value_network_params")
#: The targets that follow their source exactly (τ = 1 after every step): IQL's V(s') uses the current V.
EXACT_TARGETS = ("target_value_network_params",)


@dataclass
class IQLConfig:
    """IQL hyper-parameters (defaults: SEABO's and IQL's D4RL locomotion settings)."""

    iterations: int = 1_000_000
    batch_size: int = 256
    lr: float = 3e-4
    num_cells: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    tau: float = 0.005
    temperature: float = 3.0
    expectile: float = 0.7
    cosine_actor_lr: bool = True   # the actor's lr follows 0.5 (1 + cos(π t / iterations)) (SEABO's CosineAnnealingLR)
    compile: bool = False          # torch.compile the update (loss, backward, Adam, Polyak)

    def __post_init__(self):
        for name in ("iterations", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {self.expectile}")
        if self.lr <= 0 or self.temperature <= 0:
            raise ValueError(f"lr and temperature must be > 0, got {self.lr}, {self.temperature}")


def make_iql_loss(obs_dim: int, action_spec, cfg: IQLConfig, *, standardizer: InputStandardizer | None = None) -> IQLLoss:
    """TorchRL's IQLLoss (``loss_function="l2"``, two Q-networks and their Polyak target, a state-value
    network, TD(0) targets at ``cfg.gamma``) over ``observation [*B, obs_dim]`` and ``action [*B, act]``.

    The actor: :func:`~torchrl_qvirl.modules.make_posterior_policy` (MLP → NormalParamExtractor →
    TanhNormal over the action box); Q: MLP over concat(s, a) → ``state_action_value [*B, 1]``;
    V: MLP over s → ``state_value [*B, 1]``. ``standardizer``: the observations' affine standardisation
    in front of each network (None: raw observations, as SEABO's IQL).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
        >>> loss = make_iql_loss(3, spec, IQLConfig(num_cells=(16,)))
        >>> batch = TensorDict(observation=torch.randn(5, 3), action=torch.rand(5, 2) * 2 - 1,
        ...                    next=TensorDict(observation=torch.randn(5, 3), reward=torch.randn(5, 1),
        ...                                    done=torch.zeros(5, 1, dtype=torch.bool),
        ...                                    terminated=torch.zeros(5, 1, dtype=torch.bool), batch_size=[5]),
        ...                    batch_size=[5])
        >>> sorted(k for k in loss(batch).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue', 'loss_value']
    """
    act_dim = action_spec.shape[-1]
    cells = list(cfg.num_cells)
    pre = [standardizer] if standardizer is not None else []

    class _StateAction(nn.Module):
        """concat(standardised s, a) → MLP → Q [*B, 1]."""

        def __init__(self):
            super().__init__()
            self.pre = nn.Sequential(*pre)
            self.mlp = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=cells, activation_class=nn.ReLU)

        def forward(self, observation, action):
            return self.mlp(torch.cat([self.pre(observation), action], -1))

    actor = make_posterior_policy(obs_dim, action_spec, num_cells=cells, activation="relu", standardizer=standardizer)
    qvalue = ValueOperator(_StateAction(), in_keys=["observation", "action"], out_keys=["state_action_value"])
    value = ValueOperator(nn.Sequential(*pre, MLP(in_features=obs_dim, out_features=1, num_cells=cells,
                                                  activation_class=nn.ReLU)),
                          in_keys=["observation"], out_keys=["state_value"])
    loss = IQLLoss(actor, qvalue, value, loss_function="l2", temperature=cfg.temperature, expectile=cfg.expectile)
    loss.make_value_estimator(gamma=cfg.gamma)
    # IQLLoss reads V(s')'s parameters as ``value_network_params.data``, which torch.vmap forbids; an explicit
    # copy, refreshed after every step (EXACT_TARGETS), gives the same numbers and vmaps
    loss.target_value_network_params = TensorDictParams(loss.value_network_params.data.clone(), no_convert=True)
    SoftUpdate(loss, tau=cfg.tau)  # declares the targets updated (polyak_update_ makes the steps)
    return loss


def polyak_update_(params: TensorDictBase, tau: float, exact: Sequence[str] = EXACT_TARGETS) -> None:
    """target ← (1 − τ) target + τ source for every ``target_<name>`` entry of ``params`` (in place);
    the targets named in ``exact`` are copied from their source (τ = 1).

    ``params``: ``TensorDict.from_module(loss)`` of one loss, or :class:`VmappedLoss`'s stacked
    ``[K, ...]`` parameters. TorchRL's :class:`~torchrl.objectives.SoftUpdate` makes the same step but
    finds the targets among one LossModule's children, which a stacked ensemble does not have; on one
    loss the two agree exactly (tested).
    """
    with torch.no_grad():
        for name in list(params.keys()):
            if isinstance(name, str) and name.startswith("target_") and name[len("target_"):] in params.keys():
                source = params.get(name[len("target_"):])
                target = params.get(name)
                if isinstance(target, TensorDictBase) and not target.is_empty():
                    if name in exact:
                        target.data.copy_(source.data)
                    else:
                        target.data.lerp_(source.data, tau)


def _groups(module, members: int) -> list[list[torch.Tensor]]:
    """The trainable leaves of each of :data:`PARAM_GROUPS` (stacked over members when ``members > 1``)."""
    params = module.params if members > 1 else TensorDict.from_module(module)
    return [[p for p in params.get(name).values(True, True) if p.requires_grad] for name in PARAM_GROUPS]


def make_iql_members(obs_dim: int, action_spec, cfg: IQLConfig, seeds: Sequence[int], *,
                     standardizer: InputStandardizer | None = None) -> nn.Module:
    """K = ``len(seeds)`` IQL losses (member k initialised under ``torch.manual_seed(seeds[k])``) as one
    :class:`VmappedLoss` (``randomness="error"``: IQL draws nothing, so each member equals its own run
    exactly); K = 1: the plain loss."""
    if len(seeds) == 0:
        raise ValueError("make_iql_members needs at least one seed")
    losses = []
    for seed in seeds:
        torch.manual_seed(int(seed))
        losses.append(make_iql_loss(obs_dim, action_spec, cfg, standardizer=standardizer))
    return VmappedLoss(losses, randomness="error") if len(losses) > 1 else losses[0]


def make_iql_update(module: nn.Module, cfg: IQLConfig):
    """``(update, optimizer, scheduler)``: ``update(batch) -> (out, None)`` makes one step of every member
    of ``module`` (from :func:`make_iql_members`): the IQL loss, one backward of its summed terms, one
    Adam step (three parameter groups, :data:`PARAM_GROUPS`, all at ``cfg.lr``; the actor's on the cosine
    schedule), the Polyak step of the targets (:func:`polyak_update_`), the schedule's step.
    ``cfg.compile``: the loss, backward, Adam and Polyak steps as one :func:`torch.compile` graph."""
    members = module.num_members if isinstance(module, VmappedLoss) else 1
    params = module.params if members > 1 else TensorDict.from_module(module)
    optimizer = torch.optim.Adam([{"params": g, "lr": cfg.lr} for g in _groups(module, members)])
    iterations = int(cfg.iterations)
    actor_lr = ((lambda t: 0.5 * (1.0 + math.cos(math.pi * min(t, iterations) / iterations)))
                if cfg.cosine_actor_lr else (lambda t: 1.0))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, [actor_lr, lambda t: 1.0, lambda t: 1.0])

    def step(batch):
        out = module(batch)
        optimizer.zero_grad(set_to_none=True)
        sum_losses(out).backward()
        optimizer.step()
        polyak_update_(params, cfg.tau)
        return out

    step = torch.compile(step) if cfg.compile else step

    def update(batch):
        out = step(batch)
        scheduler.step()
        return out, None

    return update, optimizer, scheduler


def train_iql(
    replay: RelabelledReplay,
    obs_dim: int,
    action_spec,
    cfg: IQLConfig,
    *,
    seeds: Sequence[int],
    standardizer: InputStandardizer | None = None,
    checkpoint: Checkpointer | None = None,
    evaluate: Callable[[list[nn.Module], int], dict] | None = None,
    evaluate_every: int | None = None,
    progress: bool = True,
    log_every: int = 5000,
    logger=None,
) -> tuple[list[IQLLoss], dict]:
    """``cfg.iterations`` IQL steps of the ``replay.num_members`` members (member k: networks initialised
    under ``torch.manual_seed(seeds[k])``, reward column k of ``replay``), one vmapped update a step.

    Every ``evaluate_every`` steps (and after the last) ``evaluate(losses, step)`` is called with the
    members' current losses (standalone copies) and its row is kept in ``stats["evaluations"]``; it runs
    with the RNGs saved and restored, so evaluating does not change training, and a resumed run keeps
    the evaluations made before. Returns ``(losses, stats)``: the K trained IQLLosses (their
    ``actor_network`` with ``actor_network_params``: :func:`iql_member_actor`) and ``{"seconds",
    "iterations_per_second", "history", "evaluations", "resumed_from", "final_lrs"}`` (``final_lrs``: each
    parameter group's learning rate after the last step).
    """
    k = replay.num_members
    if len(seeds) != k:
        raise ValueError(f"{len(seeds)} seeds for {k} members: give one network seed per member")
    module = make_iql_members(obs_dim, action_spec, cfg, seeds, standardizer=standardizer)
    update, optimizer, scheduler = make_iql_update(module, cfg)
    iterations = int(cfg.iterations)

    def members() -> list[IQLLoss]:
        return [module.member(i) for i in range(k)] if k > 1 else [module]

    run_evaluate = None
    if evaluate is not None:
        run_evaluate = lambda done: evaluate(members(), done)  # noqa: E731
    stateful = {"loss": module, "optimizer": optimizer, "scheduler": scheduler, "replay": replay}
    stats = run_loop(update, replay.sample, iterations, stateful=stateful, checkpoint=checkpoint, logger=logger,
                     summarise=lambda it, out, extra: {key: v.detach().float().mean().item() for key, v in out.items()},
                     log_every=log_every, progress=progress, desc=f"iql x{k}", prefix="iql",
                     evaluate=run_evaluate, evaluate_every=evaluate_every)
    seconds = stats["seconds"]
    done = iterations - (stats["resumed_from"] or 0)
    return members(), {"seconds": seconds, "iterations_per_second": done / seconds if seconds > 0 else float("nan"),
                       "history": stats["history"], "evaluations": stats["evaluations"],
                       "resumed_from": stats["resumed_from"], "final_lrs": dict(zip(PARAM_GROUPS, scheduler.get_last_lr()))}


def iql_member_actor(loss: IQLLoss) -> nn.Module:
    """A standalone copy of a trained IQLLoss's actor, its parameters in place (deterministic by default)."""
    import copy

    actor = copy.deepcopy(loss.actor_network)
    loss.actor_network_params.detach().clone().to_module(actor)
    return actor
