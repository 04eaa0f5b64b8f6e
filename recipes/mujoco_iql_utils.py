"""Factories and checks of recipes/mujoco_iql.py (TorchRL sota-implementations style)."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_qvirl import InputStandardizer, risk_coefficient, save_model
from torchrl_qvirl.data import (label_rewards, load_reward_labels, return_range_scale, sample_trajectories,
                                save_reward_labels, top_return_trajectories, trajectory_returns)
from torchrl_qvirl.data.mujoco_datasets import D4RL_DATASETS
from torchrl_qvirl.envs import QVIRLReward, SEABOReward
from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS, check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.record import evaluate_episodes
from torchrl_qvirl.paper.mujoco import normalised_score
from torchrl_qvirl.trainers.iql import IQLConfig, iql_member_actor

REWARDS = ("qvirl_mean", "qvirl_lcb", "seabo", "true_reward", "constant")
POSTERIOR_REWARDS = ("qvirl_mean", "qvirl_lcb")   # one labelling per seed (the seed's posterior)
SCALED_REWARDS = ("qvirl_mean", "qvirl_lcb", "true_reward")
DEMONSTRATIONS = ("dataset_top", "expert_pool")


def check_config(cfg) -> None:
    """Every problem of a ``recipes/config/mujoco_iql.yaml`` config at once, before any work (the
    dataset and the expert pool checked from their metadata: ``config_checks.pool_problem``)."""
    from config_checks import pool_problem, recipe_checker

    c = recipe_checker(cfg, "mujoco_iql", open_sections=("hydra", "defaults", "seabo"))
    task, kind = cfg.get("task"), cfg.get("dataset")
    c.choice("task", sorted(MUJOCO_ENVS))
    c.choice("dataset", list(D4RL_DATASETS))
    if task in MUJOCO_ENVS and kind in D4RL_DATASETS:
        data = Path(str(cfg.get("dataset_dir", "datasets"))) / f"{task}-{kind}"
        remake = (f"python recipes/make_demos.py 'envs=[{task}]' mujoco.demonstrations=false "
                  f"'mujoco.datasets=[{kind}]'")
        if not data.exists():
            c.problem(f"dataset: no {kind} dataset at {data} ({remake})")
        elif problem := pool_problem(data, obs_dim=MUJOCO_ENVS[task].obs_dim):
            c.problem(f"dataset: {problem} ({remake})")
    c.choice("demonstration", list(DEMONSTRATIONS))
    if cfg.get("demonstration") == "expert_pool" and task in MUJOCO_ENVS:
        pool = Path(str(cfg.get("expert_dir", "demos"))) / task
        if not pool.exists():
            c.problem(f"demonstration=expert_pool: no expert pool at {pool}")
        elif problem := pool_problem(pool, obs_dim=MUJOCO_ENVS[task].obs_dim):
            c.problem(f"demonstration=expert_pool: {problem}")
    c.seed_entries("seeds")
    seeds = list(cfg.get("seeds") or [])
    if len(set(seeds)) != len(seeds):
        c.problem(f"seeds={seeds}: repeated seeds")
    c.entries("rewards", lambda r: None if r in REWARDS else f"must be one of {list(REWARDS)}")
    rewards = list(cfg.get("rewards") or [])
    if len(set(rewards)) != len(rewards):
        c.problem(f"rewards={rewards}: repeated entries")
    c.number("lcb_quantile", 0, 0.5, open_min=True, open_max=True)
    c.boolean("scale_learned_rewards")
    for key in ("num_expert_trajectories", "qvirl.iterations", "qvirl.batch_size", "qvirl.kl_batch_size",
                "qvirl.embedding_dim", "qvirl.num_contrast_actions", "iql.iterations", "iql.batch_size",
                "bc.iterations", "eval.episodes", "eval.every", "threads"):
        c.integer(key, 1)
    c.seed("eval.seed")
    c.number("qvirl.expert_kl_proportion", 0, 1)
    for key in ("qvirl.lr", "qvirl.prior_scale", "qvirl.alpha", "bc.lr", "iql.lr", "iql.temperature"):
        c.number(key, 0, open_min=True)
    c.number("qvirl.weight_decay", 0)
    c.number("qvirl.kl_size_factor", 0, open_min=True, allow_none=True)
    c.integer("qvirl.num_proposed_contrast", 0, allow_none=True)
    c.number("qvirl.gamma", 0, 1, open_max=True)
    c.number("iql.gamma", 0, 1, open_max=True)
    c.number("iql.tau", 0, 1, open_min=True)
    c.number("iql.expectile", 0, 1, open_min=True, open_max=True)
    c.int_entries("qvirl.num_cells", 1)
    c.int_entries("iql.num_cells", 1)
    c.choice("qvirl.activation", ["relu", "elu", "tanh", "silu"])
    for key in ("iql.train", "iql.cosine_actor_lr", "iql.standardize_observations", "iql.compile", "progress"):
        c.boolean(key)
    for name, entry in (cfg.get("seabo") or {}).items():
        for p in ("alpha", "beta"):
            c.number(f"seabo.{name}.{p}", 0, open_min=True)
    if "default" not in (cfg.get("seabo") or {}):
        c.problem("seabo.default: missing (the alpha, beta of rows without their own entry)")
    c.output_dir("models_dir")
    c.output_dir("results_dir")
    c.output_dir("labels_dir")
    c.checkpointing()
    c.raise_if_any()


def iql_config(cfg) -> IQLConfig:
    i = cfg.iql
    return IQLConfig(iterations=i.iterations, batch_size=i.batch_size, lr=i.lr, num_cells=tuple(i.num_cells),
                     gamma=i.gamma, tau=i.tau, temperature=i.temperature, expectile=i.expectile,
                     cosine_actor_lr=i.cosine_actor_lr, compile=i.compile)


def observation_standardizer(cfg, dataset) -> InputStandardizer | None:
    """The dataset's observation statistics in front of IQL's networks (``iql.standardize_observations``)."""
    return InputStandardizer.from_data(dataset["observation"]) if cfg.iql.standardize_observations else None


def demonstration(cfg, dataset, seed: int):
    """The demonstration of ``seed``: the dataset's top-return trajectories (``dataset_top``, the same for
    every seed) or trajectories drawn from the expert pool (``expert_pool``, SEABO's variant here)."""
    if cfg.demonstration == "dataset_top":
        return top_return_trajectories(dataset, cfg.num_expert_trajectories)
    from torchrl_qvirl.data import load_demonstrations

    env = make_mujoco_env(cfg.task)
    experts = load_demonstrations(Path(cfg.expert_dir) / cfg.task, observation_spec=env.observation_spec["observation"],
                                  action_spec=env.action_spec)
    return sample_trajectories(experts, cfg.num_expert_trajectories, seed=seed)


def labels_dir(cfg) -> Path:
    return Path(cfg.labels_dir) / f"{cfg.task}-{cfg.dataset}" / cfg.demonstration


def seabo_settings(cfg) -> dict:
    table = OmegaConf.to_container(cfg.seabo, resolve=True)
    return dict(table.get(f"{cfg.task}-{cfg.dataset}", table["default"]))


def label_name(reward: str, seed: int) -> str:
    return f"{reward}-seed{seed}" if reward in POSTERIOR_REWARDS else reward


def make_labels(cfg, reward: str, seed: int, dataset, demos, posterior=None) -> tuple[torch.Tensor, dict]:
    """The ``[N]`` labels of ``reward`` (unscaled) and their provenance; loaded from :func:`labels_dir`
    when made before with the same settings, else made and saved there. ``posterior``: a callable
    returning the seed's trained QVIRLLoss (called only when QVIRL labels must be made)."""
    n = dataset.batch_size[0]
    prov = {"reward": reward, "task": cfg.task, "dataset": cfg.dataset, "demonstration": cfg.demonstration,
            "demonstration_transitions": int(demos.batch_size[0])}
    if reward in POSTERIOR_REWARDS:
        kappa = risk_coefficient("quantile", None, cfg.lcb_quantile) if reward == "qvirl_lcb" else 0.0
        prov |= {"seed": seed, "kappa": kappa, "qvirl": OmegaConf.to_container(cfg.qvirl, resolve=True),
                 "num_expert_trajectories": cfg.num_expert_trajectories}
    elif reward == "seabo":
        prov |= seabo_settings(cfg)
    if reward == "true_reward":
        return dataset.get(("next", "reward")).reshape(-1).float().clone(), prov
    if reward == "constant":
        return torch.ones(n), prov
    saved = load_reward_labels(labels_dir(cfg), label_name(reward, seed), num_transitions=n, provenance=prov)
    if saved is not None:
        return saved, prov
    if reward == "seabo":
        model = SEABOReward(demos, **seabo_settings(cfg))
    else:
        model = QVIRLReward(posterior(), mode="lcb" if reward == "qvirl_lcb" else "mean", kappa=prov["kappa"])
    labels = label_rewards(dataset, model, seed=seed)
    save_reward_labels(labels_dir(cfg), label_name(reward, seed), labels, prov)
    return labels, prov


def scale(cfg, reward: str, dataset, labels: torch.Tensor) -> float:
    """The factor IQL's labels are multiplied by (1 where the rule does not apply)."""
    return return_range_scale(dataset, labels) if cfg.scale_learned_rewards and reward in SCALED_REWARDS else 1.0


def trajectory_return_summary(dataset, labels) -> dict:
    _, returns = trajectory_returns(dataset, labels)
    return {"min": float(returns.min()), "max": float(returns.max()), "mean": float(returns.mean())}


def save_posterior(cfg, loss, env, seed: int) -> Path:
    directory = Path(cfg.models_dir) / f"{cfg.task}-{cfg.dataset}" / cfg.demonstration / f"seed{seed}" / "qvirl"
    save_model(directory, loss, env=env, metadata={"task": cfg.task, "dataset": cfg.dataset, "seed": seed,
                                                   "demonstration": cfg.demonstration})
    return directory


def evaluate_actor(cfg, actor) -> dict:
    """The deterministic ``actor`` on ``eval.episodes`` test episodes (the same seeds for every actor):
    ``{"returns", "mean_return", "normalised"}`` (D4RL's normalisation)."""
    info = check_mujoco_env_name(cfg.task)
    ev = evaluate_episodes(lambda: make_mujoco_env(cfg.task), actor, cfg.eval.episodes, seed=cfg.eval.seed,
                           max_steps=info.max_episode_steps, sum_keys=("reward",))
    returns = [float(r) for r in ev["episode_reward"]]
    mean = sum(returns) / len(returns)
    return {"returns": returns, "mean_return": mean,
            "normalised": normalised_score(mean, info.d4rl_random_return, info.d4rl_expert_return)}


def member_names(cfg) -> list[tuple[str, int]]:
    """The IQL members, seed-major: ``[(reward, seed), ...]``."""
    return [(r, s) for s in cfg.seeds for r in cfg.rewards]


def progress_path(cfg) -> Path:
    """``<results_dir>/<task>-<dataset>.progress.jsonl``: one line per IQL evaluation, appended as the run goes
    (a run that is stopped and resumed keeps adding to it; a step evaluated twice keeps its last line)."""
    return Path(cfg.results_dir) / f"{cfg.task}-{cfg.dataset}.progress.jsonl"


def evaluate_members(cfg, losses, step: int) -> dict:
    """Each IQL member's deterministic actor on the test episodes: ``{"<reward>/seed<k>": normalised, ...}``
    plus the per-member returns under ``"returns"``; the row is also appended to :func:`progress_path`."""
    out, returns = {}, {}
    for (reward, seed), loss in zip(member_names(cfg), losses):
        ev = evaluate_actor(cfg, iql_member_actor(loss))
        out[f"{reward}/seed{seed}"] = ev["normalised"]
        returns[f"{reward}/seed{seed}"] = ev["returns"]
    line = ", ".join(f"{k} {v:.1f}" for k, v in out.items())
    print(f"{cfg.task}-{cfg.dataset} IQL step {step}: {line}", flush=True)
    path = progress_path(cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps({"iteration": step, "iterations": cfg.iql.iterations, **out, "returns": returns}) + "\n")
    return {**out, "returns": returns}
