"""Checks of recipes/reward_transfer.py (TorchRL sota-implementations style)."""
from __future__ import annotations

from dataclasses import fields


from config_checks import classic_env_problem
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.dqn import DQNConfig
from torchrl_qvirl.trainers.offline import OfflineConfig

REWARD_MODES = ("mean", "lcb", "sample")


def checkpointer(cfg, part: str):
    """The QVIRL fit per env and each DQN agent under ``checkpoint.dir`` (None without it), tagged
    with the settings so only the same command resumes."""
    return config_checkpointer(cfg, part, keys=("seeds", "num_trajectories", "demo_dir", "reward", "qvirl", "dqn", "score"))

def check_config(cfg) -> None:
    """Every problem of a ``recipes/config/reward_transfer.yaml`` config at once (a ``ConfigError``),
    before any pool is read or any model trained."""
    from config_checks import recipe_checker

    c = recipe_checker(cfg, "reward_transfer")
    dqn_known = {f.name for f in fields(DQNConfig)} - {"gamma"}

    def env_problem(name):
        problem = classic_env_problem(name, cfg.get("demo_dir", "demos"))
        if problem:
            return problem
        dqn = (cfg.get("dqn") or {}).get(name)
        if dqn is None:
            return f"no dqn.{name} section (DQN settings per env)"
        unknown = sorted(set(dqn) - dqn_known)
        if unknown:
            return f"dqn.{name}: unknown keys {unknown} (known: {sorted(dqn_known)})"
        try:
            DQNConfig(**dict(dqn))
        except (TypeError, ValueError) as err:
            return f"dqn.{name}: {err}"
        return None

    c.entries("envs", env_problem)
    c.integer("seeds", 1)
    c.integer("num_trajectories", 1)
    c.choice("reward.mode", REWARD_MODES)
    c.number("reward.kappa", 0)
    for key in ("iterations", "batch_size", "embedding_dim"):
        c.integer(f"qvirl.{key}", 1)
    c.number("qvirl.lr", 0, open_min=True)
    c.number("qvirl.weight_decay", 0)
    c.int_entries("qvirl.num_cells", 1)
    c.number("qvirl.alpha", 0, open_min=True)
    c.number("qvirl.gamma", 0, 1, open_max=True)
    known = {f.name for f in fields(OfflineConfig)} - {"prior_scale"}
    unknown = sorted(set(cfg.get("qvirl", {}) or {}) - known)
    if unknown:
        c.problem(f"qvirl: unknown keys {unknown} (known: {sorted(known)})")
    for key in ("score.episodes", "eval.episodes", "threads"):
        c.integer(key, 1)
    c.seed("score.seed")
    c.seed("eval.seed")
    c.boolean("progress")
    c.output_dir("models_dir")
    c.checkpointing()
    c.output_file("results_path")
    c.output_file("table_path")
    c.output_file("plot_path")
    c.raise_if_any()
