"""Factories and checks of recipes/mujoco_offline.py (TorchRL sota-implementations style)."""
from __future__ import annotations

from pathlib import Path

import torch
from torchrl_qvirl.objectives import BCLoss

from torchrl_qvirl import (ContrastActions, InputStandardizer, PosteriorPolicyLoss, QVIRLActor, QVIRLEncoder, QVIRLLoss, make_posterior_policy,
                           risk_coefficient)
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS, check_mujoco_env_name
from torchrl_qvirl.modules.baselines import make_continuous_bc_actor
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.online import train_steps

DATASETS = ("medium", "medium-replay", "medium-expert")


ACTOR_KINDS = ("candidates", "policy")
RISK_MODES = ("mean", "lcb", "quantile", "cvar")


POSTERIOR_KEYS = ("num_expert_trajectories", "qvirl")
ACTING_ONLY = ("actor.num_candidates", "actor.num_proposals", "actor.proposal_noise")  # used after training
# BC reads only qvirl's network and batch settings (num_cells, activation, batch_size, weight_decay)
QVIRL_ONLY = tuple(f"qvirl.{k}" for k in ("iterations", "kl_batch_size", "expert_kl_proportion", "lr", "embedding_dim",
                                          "alpha", "gamma", "prior_scale", "num_contrast_actions",
                                          "num_proposed_contrast", "kl_size_factor"))


def checkpointer(cfg, part: str, keys=POSTERIOR_KEYS, drop=()):
    """Each (task, dataset, seed, method) under ``checkpoint.dir`` (None without it), tagged with the
    config entries that method depends on: the posterior not on ``actor`` nor ``bc``, no part on
    ``seeds`` (a seed's run is the same whether 1 or 3 seeds run, so ``seeds=3`` resumes ``seeds=1``'s)
    nor on how the trained apprentice picks its actions (``ACTING_ONLY``); BC not on QVIRL's own
    options (``QVIRL_ONLY``, passed as ``drop``)."""
    return config_checkpointer(cfg, part, keys=keys, drop=ACTING_ONLY + tuple(drop))

def check_config(cfg) -> None:
    """Every problem of a ``recipes/config/mujoco_offline.yaml`` config at once, before any work."""
    from config_checks import recipe_checker

    c = recipe_checker(cfg, "mujoco_offline")

    def task_problem(name):
        """Every input of the task (its expert pool and each dataset, metadata only: pool_problem), so a
        bad one for the last task is found before the first task trains."""
        from config_checks import pool_problem

        if name not in MUJOCO_ENVS:
            return f"must be one of {sorted(MUJOCO_ENVS)}"
        obs_dim, problems = MUJOCO_ENVS[name].obs_dim, []
        pool = Path(str(cfg.get("expert_dir", "demos"))) / name
        if not pool.exists():
            problems.append(f"no expert pool at {pool} (train the expert, then "
                            f"python recipes/make_demos.py envs=[{name}])")
        elif problem := pool_problem(pool, obs_dim=obs_dim):
            problems.append(f"expert pool: {problem} (python recipes/make_demos.py envs=[{name}])")
        for kind in cfg.get("datasets") or []:
            data = Path(str(cfg.get("dataset_dir", "datasets"))) / f"{name}-{kind}"
            if kind not in DATASETS:
                continue
            if not data.exists():
                problems.append(f"no {kind} dataset at {data} (python recipes/make_demos.py envs=[{name}])")
            elif problem := pool_problem(data, obs_dim=obs_dim):
                problems.append(f"{kind} dataset: {problem} (python recipes/make_demos.py envs=[{name}])")
        return "; ".join(problems) or None

    c.entries("tasks", task_problem)
    c.entries("datasets", lambda k: None if k in DATASETS else f"must be one of {list(DATASETS)}")
    c.choice("actor.kind", list(ACTOR_KINDS))
    c.choice("actor.mode", list(RISK_MODES))
    c.number("actor.kappa", 0, allow_none=True)
    c.number("actor.quantile", 0, 1, open_min=True, open_max=True)
    actor = cfg.get("actor", {})
    if actor.get("mode") == "lcb" and actor.get("kappa") is None:
        c.problem("actor.mode=lcb needs actor.kappa (Eq. 11's kappa >= 0)")
    for key in ("seeds", "num_expert_trajectories", "qvirl.iterations", "qvirl.batch_size", "qvirl.kl_batch_size",
                "qvirl.embedding_dim", "qvirl.num_contrast_actions", "actor.num_candidates", "actor.iterations", "bc.iterations",
                "eval.episodes", "threads"):
        c.integer(key, 1)
    c.seed("eval.seed")
    c.number("qvirl.expert_kl_proportion", 0, 1)
    for key in ("qvirl.lr", "qvirl.prior_scale", "qvirl.alpha", "bc.lr", "actor.lr", "actor.alpha_init"):
        c.number(key, 0, open_min=True)
    c.number("qvirl.weight_decay", 0)
    c.number("qvirl.kl_size_factor", 0, open_min=True, allow_none=True)
    c.number("qvirl.gamma", 0, 1, open_max=True)
    c.int_entries("qvirl.num_cells", 1)
    c.choice("qvirl.activation", ["relu", "elu", "tanh", "silu"])
    c.boolean("actor.fixed_alpha")
    c.boolean("actor.propose")
    c.integer("qvirl.num_proposed_contrast", 0, allow_none=True)
    c.integer("actor.num_proposals", 0)
    c.number("actor.proposal_noise", 0)
    proposals, candidates = actor.get("num_proposals"), actor.get("num_candidates")
    if isinstance(proposals, int) and proposals > 0 and actor.get("kind") != "policy":
        c.problem("actor.num_proposals > 0 needs actor.kind=policy (the policy is what proposes the candidates)")
    if isinstance(proposals, int) and isinstance(candidates, int) and proposals > candidates:
        c.problem(f"actor.num_proposals={proposals} exceeds actor.num_candidates={candidates}")
    if actor.get("propose") and actor.get("kind") != "policy":
        c.problem("actor.propose=true needs actor.kind=policy (the policy is what proposes)")
    c.boolean("progress")
    c.output_dir("models_dir")
    c.output_file("results_path")
    c.output_file("table_path")
    c.checkpointing()
    c.raise_if_any()


def standardizer(demos, unlabelled) -> InputStandardizer:
    """Observation statistics of the demonstration and the unlabelled data together."""
    return InputStandardizer.from_data(torch.cat([demos["observation"], unlabelled["observation"]]))


def mixed_replay(cfg, demos, unlabelled, seed: int, kl_effective_size: float | None = None) -> QVIRLReplay:
    """Expert rows, and KL rows from the demonstration and the unlabelled data in ``qvirl.expert_kl_proportion``."""
    q, p = cfg.qvirl, float(cfg.qvirl.expert_kl_proportion)
    return QVIRLReplay(demos, unlabelled=unlabelled, batch_size=q.batch_size, kl_batch_size=q.kl_batch_size,
                       proportions={"expert": p, "unlabelled": 1.0 - p}, seed=seed, kl_effective_size=kl_effective_size)


def train_qvirl(cfg, task: str, action_spec, demos, unlabelled, seed: int, part: str):
    """QVIRL over (s, a) (App. B.3: contrast actions from the box) with the unlabelled transitions in
    the KL set (App. B.2). ``qvirl.kl_size_factor=λ``: the KL weighs as λ·N_E transitions (an
    expectation over the KL set) instead of its sum over all of them (~300 N_E with one expert
    trajectory and 300k unlabelled transitions). ``actor.kind=policy actor.propose=true``: the mean
    policy trains alongside (same batch, one Adam) and proposes Eq. 6's next-state action and
    ``qvirl.num_proposed_contrast`` of Eq. 9's contrast actions (App. B.3's suggestion): μ_Q is pushed
    down where the apprentice would act, not only at uniform actions. Returns ``(loss, policy, stats)``
    (``policy`` None unless proposed; the loss's encoder is the posterior)."""
    info = check_mujoco_env_name(task)
    q = cfg.qvirl
    torch.manual_seed(seed)
    encoder = QVIRLEncoder.mlp(info.obs_dim, None, action_dim=info.action_dim, embedding_dim=q.embedding_dim,
                               num_cells=tuple(q.num_cells), activation=q.activation,
                               standardizer=standardizer(demos, unlabelled))
    actor = cfg.get("actor") or {}  # a config without an apprentice (recipes/mujoco_iql.py): the posterior alone
    joint = actor.get("kind") == "policy" and actor.get("propose", False)
    policy, policy_losses, proposals, keys = None, {}, {}, POSTERIOR_KEYS
    if joint:
        policy, policy_losses["mean"] = _policy_loss(cfg, task, action_spec, demos, unlabelled, encoder, apprentice_kappa(cfg))
        proposals = dict(proposal=policy, num_proposed_contrast=int(q.get("num_proposed_contrast") or 0))
        part, keys = part.replace("qvirl-", "qvirl-proposed-"), keys + ("actor",)
    contrast = ContrastActions(action_spec=action_spec, num_contrast_actions=q.num_contrast_actions, **proposals)
    loss = QVIRLLoss(encoder, alpha=q.alpha, gamma=q.gamma, prior_loc=0.0, prior_scale=q.prior_scale,
                     num_expert=demos.batch_size[0], contrast=contrast)
    size = q.get("kl_size_factor")
    replay = mixed_replay(cfg, demos, unlabelled, seed, kl_effective_size=None if size is None else size * demos.batch_size[0])
    stats = train_steps(loss, replay.sample, q.iterations, lr=q.lr, weight_decay=q.weight_decay, prefix="qvirl",
                        progress=cfg.progress, checkpoint=checkpointer(cfg, part, keys), stateful={"replay": replay},
                        policy_losses=policy_losses, policy_lr=actor.get("lr", 3e-4))
    return loss, policy, stats


def apprentice_kappa(cfg) -> float:
    """κ of Eq. 11 for ``actor.mode`` (mean: 0; lcb: ``actor.kappa``; quantile/cvar of ``actor.quantile``)."""
    a = cfg.actor
    return risk_coefficient(a.mode, a.get("kappa"), a.get("quantile", 0.1))


def _policy_loss(cfg, task: str, action_spec, demos, unlabelled, encoder, kappa: float = 0.0):
    """A TanhNormal policy and its :class:`PosteriorPolicyLoss` (score μ_Q − κσ_Q) on ``encoder``."""
    info = check_mujoco_env_name(task)
    policy = make_posterior_policy(info.obs_dim, action_spec, num_cells=tuple(cfg.qvirl.num_cells),
                                   activation=cfg.qvirl.activation, standardizer=standardizer(demos, unlabelled))
    return policy, PosteriorPolicyLoss(policy, encoder, kappa=kappa, alpha_init=cfg.actor.alpha_init,
                                       fixed_alpha=cfg.actor.fixed_alpha)


def train_bc(cfg, task: str, action_spec, demos, unlabelled, seed: int, part: str):
    """Behavioural cloning (TorchRL's BCLoss, L2) on the demonstration only."""
    info = check_mujoco_env_name(task)
    torch.manual_seed(seed)
    actor = make_continuous_bc_actor(info.obs_dim, action_spec, num_cells=tuple(cfg.qvirl.num_cells),
                                     activation=cfg.qvirl.activation, standardizer=standardizer(demos, unlabelled))
    replay = QVIRLReplay(demos, batch_size=cfg.qvirl.batch_size, seed=seed + 1)
    stats = train_steps(BCLoss(actor, loss_function="l2"), lambda: replay.expert.sample(cfg.qvirl.batch_size),
                        cfg.bc.iterations, lr=cfg.bc.lr, weight_decay=cfg.qvirl.weight_decay, prefix="bc",
                        progress=cfg.progress, checkpoint=checkpointer(cfg, part, POSTERIOR_KEYS + ("bc",), drop=QVIRL_ONLY), stateful={"replay": replay})
    return actor, stats


def make_apprentice(cfg, task: str, action_spec, demos, unlabelled, loss, policy, seed: int, part: str):
    """The QVIRL apprentice, scoring actions by μ_Q − κσ_Q (Eq. 11; κ from ``actor.mode``: 0 for the
    mean apprentice, the LCB / quantile ones the paper uses on MuJoCo). ``actor.kind=candidates``: the
    argmax of the score over ``actor.num_candidates`` uniform actions at every step (Sec. 4.2, App. B.3);
    ``policy``: a TanhNormal :class:`~torchrl.modules.ProbabilisticActor` maximising E_π[score] +
    entropy (:class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss`) at the demonstration's and
    the unlabelled states, in the QVIRL loss's proportions: the ``policy`` trained with the posterior
    (``actor.propose``), else one trained now for ``actor.iterations`` steps on the frozen posterior.
    Deterministic at evaluation (tanh of the mean). ``actor.num_proposals=P > 0`` (with ``policy``):
    candidates instead, P of the ``actor.num_candidates`` around the policy's action (its own and
    Gaussian perturbations of ``actor.proposal_noise`` half-widths; App. B.3), the rest uniform, and
    the argmax of the score. Returns ``(actor, policy, stats)`` (policy None for candidates; stats None
    unless trained here)."""
    a = cfg.actor
    candidates = dict(mode=a.mode, kappa=a.get("kappa"), quantile=a.get("quantile", 0.1), spec=action_spec,
                      num_candidates=a.num_candidates)
    if a.kind == "candidates":
        return QVIRLActor(loss.encoder_network, **candidates), None, None
    stats = None
    if policy is None:
        policy, stats = _fit_policy(cfg, task, action_spec, demos, unlabelled, loss, seed, part)
    if a.get("num_proposals"):
        return QVIRLActor(loss.encoder_network, proposal=policy, num_proposals=a.num_proposals,
                          proposal_noise=a.proposal_noise, **candidates), policy, stats
    return policy, policy, stats


def _fit_policy(cfg, task: str, action_spec, demos, unlabelled, loss, seed: int, part: str):
    """A policy trained for ``actor.iterations`` steps on the frozen posterior ``loss``."""
    torch.manual_seed(seed)
    policy, actor_loss = _policy_loss(cfg, task, action_spec, demos, unlabelled, loss.encoder_network, apprentice_kappa(cfg))
    replay = mixed_replay(cfg, demos, unlabelled, seed + 2)
    stats = train_steps(actor_loss, replay.sample, cfg.actor.iterations, lr=cfg.actor.lr, prefix="policy",
                        progress=cfg.progress, stateful={"replay": replay},
                        checkpoint=checkpointer(cfg, part, POSTERIOR_KEYS + ("actor",)))
    return policy, stats
