"""The ensemble of recipes/safety_online.py (``ensemble.members=K``): K posteriors, member k trained (by the
recipe's ``train_member``) as the single run of seed K·seed + k would be, in ``workers`` processes side by
side, and the apprentices of their mixture."""
from __future__ import annotations

import torch
from omegaconf import OmegaConf
from safety_utils import apprentice_candidates, checkpointer, make_apprentice_policies

from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.modules import candidate_apprentices
from torchrl_qvirl.modules.baselines import MeanActionEnsemble
from torchrl_qvirl.modules.posterior_ensemble import ensemble_encoder
from torchrl_qvirl.record.loggers import ScalarRecorder
from torchrl_qvirl.trainers.online import train_steps
from torchrl_qvirl.trainers.workers import map_in_processes


def member_seeds(cfg) -> list[int]:
    """``ensemble.members=K``: the run of seed s trains K posteriors, member k exactly as the single run
    of seed K·s + k would (its own BC, replay and collection), so ``seed=0, 1, 2`` with K = 3 ensemble the
    single runs of seeds 0–2, 3–5 and 6–8. K = 1: ``[seed]``, the single run."""
    k = int(cfg.get("ensemble", {}).get("members", 1))
    return [k * cfg.seed + i for i in range(k)]


def train_members(train_member, cfg, demos, action_spec, logger=None) -> list[dict]:
    """``train_member(cfg, seed, demos, action_spec, logger)`` (the recipe's training of one posterior) of
    every seed of :func:`member_seeds`; with ``workers=W > 1`` and K > 1 members,
    in W worker processes of ``threads`` threads each (:func:`~torchrl_qvirl.trainers.workers.map_in_processes`):
    each member is reseeded and trains from its own data, so it is the same as in this process; what it
    logs is recorded there and replayed into ``logger`` here, member by member."""
    seeds = member_seeds(cfg)
    workers = int(cfg.get("workers", 1))
    if workers == 1 or len(seeds) == 1:  # in this process: logged live, not replayed at the end
        return [train_member(cfg, seed, demos, action_spec, logger) for seed in seeds]
    jobs = [(train_member, cfg, seed, demos, action_spec, logger is not None) for seed in seeds]
    members = map_in_processes(train_member_recorded, jobs, workers=workers, threads=cfg.threads)
    for member in members:
        member.pop("logged").replay(logger)
    return members


def train_member_recorded(train_member, cfg, seed: int, demos, action_spec, log: bool) -> dict:
    """``train_member`` in a worker process (pickled by name: the recipe's module-level function): its
    scalars (``log``) kept in a ``ScalarRecorder`` under ``"logged"``."""
    recorder = ScalarRecorder()
    return train_member(cfg, seed, demos, action_spec, recorder if log else None) | {"logged": recorder}


def run_statistics(members: list) -> dict:
    """The results file's ``train`` (seconds, online frames, where it resumed from) and ``history``; with
    K > 1 members, ``train`` sums theirs and ``members`` holds each one's, ``history`` member 0's."""
    def train(m):
        return {k: m["train"][k] for k in ("seconds", "online_frames", "resumed_from")}

    if len(members) == 1:
        return {"train": train(members[0]), "history": members[0]["train"]["history"]}
    return {"train": {"seconds": sum(m["train"]["seconds"] for m in members),
                      "online_frames": sum(m["train"]["online_frames"] for m in members),
                      "resumed_from": [m["train"]["resumed_from"] for m in members]},
            "history": members[0]["train"]["history"],
            "members": [{"seed": m["seed"], "train": train(m), "history": m["train"]["history"]} for m in members]}


def member_config(cfg, seed: int):
    """A copy of ``cfg`` with ``seed``: what the member's own single run would read."""
    member = cfg.copy()
    OmegaConf.update(member, "seed", seed)
    return member


def ensemble_apprentices(cfg, members: list, demos, action_spec, logger=None) -> tuple[dict, dict]:
    """K > 1 members: ``(apprentices, fits)``. QVIRL-mean and QVIRL-RA over the members' mixture
    (``posterior_ensemble``: μ̄ = mean μ_k, σ̄² = mean σ_k² + var_k μ_k), with the recipe's candidates or
    (``actor.kind=policy``) as policies fitted to it (:func:`ensemble_policies`, their training histories in
    ``fits``; the candidate ones too with ``actor.compare_candidates``). BC is member 0's, BC-ensemble the
    mean of the members' BC actions (the control: does averaging clones gain what averaging posteriors does?)."""
    encoder = ensemble_encoder([m["loss"] for m in members])
    policy = cfg.actor.get("kind", "candidates") == "policy"
    candidates = {} if policy and not cfg.actor.compare_candidates else candidate_apprentices(
        encoder, quantile=cfg.actor.quantile, **apprentice_candidates(cfg, demos, action_spec))
    actors, fits = candidates, {}
    if policy:
        actors, fits = ensemble_policies(cfg, members, demos, action_spec, encoder, logger)
        actors |= {f"{name} (candidates)": actor for name, actor in candidates.items()}
    if "bc" in cfg.baselines:
        actors |= {"BC": members[0]["bc"], "BC-ensemble": MeanActionEnsemble([m["bc"] for m in members])}
    return actors, fits


def ensemble_policies(cfg, members: list, demos, action_spec, encoder, logger=None) -> tuple[dict, dict]:
    """``actor.kind=policy`` with K > 1 members: ``(policies, histories)``. Fresh mean and RA TanhNormal
    apprentices trained on the mixture's score μ̄ − κσ̄ (:class:`~torchrl_qvirl.PosteriorPolicyLoss` on the
    frozen ensemble ``encoder``), ``train.iterations`` steps each, on batches like those the members trained
    their own policies on: expert rows, and KL rows from the demonstrations and every member's online
    transitions (``train.expert_kl_proportion``). A member's own policies follow its posterior alone; these
    follow the mixture, whose σ̄ also counts the members' disagreement."""
    torch.manual_seed(cfg.seed)
    p = cfg.train.expert_kl_proportion
    online = torch.cat([m["online"] for m in members])
    replay = QVIRLReplay(demos, online_capacity=online.shape[0], batch_size=cfg.train.batch_size,
                         kl_batch_size=cfg.train.kl_batch_size, proportions={"expert": p, "online": 1.0 - p}, seed=cfg.seed)
    replay.extend_online(online)
    policies, losses = make_apprentice_policies(cfg, action_spec, demos, encoder)
    histories = {}
    for name, loss in losses.items():
        histories[name] = train_steps(loss, replay.sample, cfg.train.iterations, lr=cfg.actor.policy_lr,
                                      logger=logger, prefix=f"ensemble/{name}", progress=cfg.progress,
                                      checkpoint=checkpointer(cfg, f"ensemble/{name}"), stateful={"replay": replay})["history"]
    return policies, histories
