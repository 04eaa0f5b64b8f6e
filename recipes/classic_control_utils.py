"""Factories and checks of recipes/classic_control.py (TorchRL sota-implementations style)."""
from __future__ import annotations

from dataclasses import fields

from config_checks import classic_env_problem
import torch

from torchrl_qvirl.data import sample_trajectories
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.offline import METHODS, OfflineConfig

ACTIVATIONS = ("elu", "relu", "tanh", "silu")


def checkpointer(cfg, part: str):
    """One checkpoint per env, method and trajectory count under ``checkpoint.dir`` (None without it),
    tagged with the training settings so only the same command resumes (a finished part is restored
    without training)."""
    return config_checkpointer(cfg, part, keys=("train", "seeds", "demo_dir", "held_out"))

def held_out_draw(pool, demos, num_trajectories: int, seed: int):
    """``num_trajectories`` pool trajectories outside ``demos`` (seeded; a clear error when the pool is too small)."""
    outside = pool[~torch.isin(pool.get("traj_id").reshape(-1), demos.get("traj_id").reshape(-1).unique())]
    available = int(outside.get("traj_id").unique().numel())
    if available < num_trajectories:
        raise ValueError(f"held_out.trajectories={num_trajectories}: the pool has only {available} trajectories "
                         f"outside a draw of {int(demos.get('traj_id').unique().numel())}")
    return sample_trajectories(outside, num_trajectories, seed=seed)


def check_config(cfg) -> None:
    """Every problem of a ``recipes/config/classic_control.yaml`` config at once (a ``ConfigError``),
    before any pool is read or any model trained: each env and its demonstration pool, each method,
    each trajectory count, ranges and types of ``train.*``, the output paths."""
    from config_checks import recipe_checker

    c = recipe_checker(cfg, "classic_control")

    c.entries("envs", lambda name: classic_env_problem(name, cfg.get("demo_dir", "demos")))
    c.entries("methods", lambda m: None if m in METHODS else f"must be one of {list(METHODS)}")
    c.int_entries("num_trajectories", 1)
    c.integer("seeds", 1)
    c.integer("eval_episodes", 1)
    c.seed("eval_seed")
    for key in ("iterations", "batch_size", "embedding_dim"):
        c.integer(f"train.{key}", 1)
    c.number("train.lr", 0, open_min=True)
    c.number("train.avril_lr", 0, open_min=True, optional=True, allow_none=True)
    c.number("train.weight_decay", 0)
    c.int_entries("train.num_cells", 1)
    c.choice("train.activation", ACTIVATIONS)
    c.number("train.alpha", 0, open_min=True)
    c.number("train.gamma", 0, 1, open_max=True)
    c.number("train.avril_gamma", 0, 1)
    c.number("train.avril_lambda", 0)
    c.boolean("train.compile", optional=True)
    known = {f.name for f in fields(OfflineConfig)} - {"prior_scale"}
    unknown = sorted(set(cfg.get("train", {}) or {}) - known)
    if unknown:
        c.problem(f"train: unknown keys {unknown} (known: {sorted(known)})")
    c.integer("held_out.trajectories", 0)
    c.integer("held_out.every", 1)
    c.entries("held_out.methods", lambda m: None if m in METHODS else f"must be one of {list(METHODS)}")
    c.integer("threads", 1)
    c.boolean("progress")
    c.output_dir("models_dir")
    c.output_file("results_path")
    c.output_file("plot_path")
    c.checkpointing()
    c.raise_if_any()
