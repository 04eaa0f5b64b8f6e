"""Config checks of the small recipes (``train_expert.py``, ``gridworld.py``, ``make_demos.py``): every
problem at once (a ``ConfigError``), before any work. The large recipes have theirs in ``<recipe>_utils.py``."""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from torchrl_qvirl.envs.classic_control import check_classic_env_name
from torchrl_qvirl.envs.gridworld import GRIDWORLD_EXPERIMENTS
from torchrl_qvirl.data.mujoco_datasets import D4RL_DATASETS
from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS
from torchrl_qvirl.envs.safety import SAFETY_TASKS
from torchrl_qvirl.trainers.config_check import ConfigChecker
from torchrl_qvirl.trainers.sac import SACConfig


CONFIG_DIR = Path(__file__).resolve().parent / "config"


def config_schema(name: str):
    """The recipe's default config ``recipes/config/<name>.yaml``, with the configs its ``defaults`` list
    names merged under it (hydra's composition, without hydra): every key a run of it may carry."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(CONFIG_DIR / f"{name}.yaml")
    merged = OmegaConf.create({})
    for entry in cfg.get("defaults") or []:
        if isinstance(entry, str) and entry != "_self_" and (CONFIG_DIR / f"{entry}.yaml").exists():
            merged = OmegaConf.merge(merged, config_schema(entry))
    return OmegaConf.merge(merged, {k: v for k, v in cfg.items() if k != "defaults"})


def recipe_checker(cfg, recipe: str, *, open_sections=("hydra", "defaults")) -> ConfigChecker:
    """A :class:`ConfigChecker` for ``recipe`` that already holds the unknown keys of ``cfg`` (a key added
    with hydra's ``+`` that the recipe's config does not have, with the nearest valid name)."""
    checker = ConfigChecker(cfg, recipe)
    checker.no_unknown_keys(config_schema(recipe), open_sections=open_sections)
    return checker


def pool_problem(path, *, obs_dim: int | None = None) -> str | None:
    """The problem of the demonstration pool or dataset at ``path`` (a tensordict memmap directory) that
    shows without reading its data, or None: not a directory, an unreadable ``meta.json``, a missing or
    truncated ``<key>.memmap`` (:func:`~torchrl_qvirl.data.demonstrations.check_memmap_files`: sizes
    from the metadata), a key of :data:`~torchrl_qvirl.data.REQUIRED_KEYS` missing, observations not
    ``obs_dim`` wide. Reads the ``meta.json`` files and the files' sizes only (milliseconds for a pool of
    any size), so a recipe checks every pool it will load before the first one trains; the values
    (and digests) are checked when the pool is loaded."""
    import json

    from torchrl_qvirl.data import REQUIRED_KEYS
    from torchrl_qvirl.data.demonstrations import DemonstrationError, check_memmap_files

    path = Path(str(path))
    if not path.is_dir():
        return f"{path} is not a demonstration pool (a tensordict memmap directory)"
    try:
        check_memmap_files(path)
        metas = {(): json.loads((path / "meta.json").read_text())}
        if (path / "next" / "meta.json").exists():
            metas[("next",)] = json.loads((path / "next" / "meta.json").read_text())
    except (DemonstrationError, OSError, ValueError) as err:
        return f"corrupt pool: {err}"
    keys = {(*prefix, k): v for prefix, meta in metas.items() for k, v in meta.items()
            if isinstance(v, dict) and "shape" in v}
    missing = [".".join(k) if isinstance(k, tuple) else k for k in REQUIRED_KEYS
               if (k if isinstance(k, tuple) else (k,)) not in keys]
    if missing:
        return f"corrupt pool {path}: its meta.json lists no {missing}"
    width = list(keys[("observation",)]["shape"])[1:]
    if obs_dim is not None and width != [obs_dim]:
        return f"pool {path}: observations of shape {width}, the env's are [{obs_dim}] (a pool of another env?)"
    return None


def classic_env_problem(name, demo_dir) -> str | None:
    """A classic-control env name and its demonstration pool under ``demo_dir`` (:func:`pool_problem`):
    the problem, or None."""
    problem = _classic(name)
    if problem:
        return problem
    pool = Path(str(demo_dir)) / name
    if not pool.exists():
        return f"no demonstration pool at {pool} (make it: python recipes/make_demos.py envs=[{name}])"
    problem = pool_problem(pool, obs_dim=check_classic_env_name(name).obs_dim)
    if problem:
        return f"{problem} (remake it: python recipes/make_demos.py envs=[{name}])"
    return None


def _classic(name):
    try:
        check_classic_env_name(name)
    except ValueError as err:
        return str(err)
    return None


def check_train_expert(cfg) -> None:
    c = recipe_checker(cfg, "train_expert")
    name = cfg.get("env", {}).get("name")
    if name in MUJOCO_ENVS:  # SAC: the `sac` section, not the DQN ones
        sac = {k: v for k, v in (cfg.get("sac") or {}).items() if k != "eval_episodes"}
        if sac.get("snapshot_score") == "auto":
            sac["snapshot_score"] = MUJOCO_ENVS[name].medium_return
        c.output_dir("output.snapshot_dir", optional=True)
        known = {f.name for f in fields(SACConfig)}
        if set(sac) - known:
            c.problem(f"sac: unknown keys {sorted(set(sac) - known)} (known: {sorted(known)})")
        else:
            c.valid("sac", lambda _: SACConfig(**sac))
        c.integer("sac.eval_episodes", 1)
        _common_train_expert(c)
        return
    c.valid("env.name", lambda name: check_classic_env_name(name))
    if name not in (cfg.get("presets") or {}):
        c.problem(f"env.name={name!r}: no entry under presets (the per-env settings): known {sorted(cfg.get('presets') or {})}")
        c.raise_if_any()  # the other entries interpolate the preset: they cannot be read
    for key in ("env.num_envs", "collector.total_frames", "collector.frames_per_batch", "collector.annealing_frames",
                "buffer.size", "buffer.batch_size", "eval.interval_frames", "eval.episodes"):
        c.integer(key, 1)
    c.integer("collector.init_random_frames", 0)
    c.seed("seed")
    for key in ("collector.eps_start", "collector.eps_end"):
        c.number(key, 0, 1)
    c.number("optim.lr", 0, open_min=True)
    c.number("optim.max_grad_norm", 0, open_min=True)
    c.number("loss.gamma", 0, 1, open_max=True)
    c.number("loss.tau", 0, 1, open_min=True)
    c.number("loss.updates_per_frame", 0, open_min=True)
    c.number("eval.stop_return", optional=True, allow_none=True)
    c.int_entries("network.num_cells", 1)
    _common_train_expert(c)


def _common_train_expert(c: ConfigChecker) -> None:
    for key in ("eval.final_episodes", "num_threads"):
        c.integer(key, 1)
    c.seed("eval.seed")
    c.seed("eval.final_seed")
    c.output_file("output.checkpoint")
    c.output_file("output.results")
    c.boolean("output.save_best")
    c.checkpointing()
    c.raise_if_any()


def check_gridworld(cfg) -> None:
    c = recipe_checker(cfg, "gridworld")
    c.choice("experiment", sorted(GRIDWORLD_EXPERIMENTS))
    c.choice("kl", ["meanfield", "full"])
    c.choice("reward_parameterization", ["state_action", "state"])
    if cfg.get("reward_parameterization") == "state" and cfg.get("kl") != "full":
        c.problem("reward_parameterization=state ties R(s, ·) through a prior covariance: it needs kl=full")
    for key in ("iterations", "embedding_dim"):
        c.integer(key, 1)
    c.seed("seed")
    c.number("lr", 0, open_min=True)
    c.number("tie_scale", 0, open_min=True)
    c.number("risk_kappa", 0)
    c.output_file("results_path")
    c.output_file("plot_path", optional=True)
    c.output_dir("models_dir", optional=True)
    c.checkpointing()
    c.raise_if_any()


def check_make_demos(cfg) -> None:
    c = recipe_checker(cfg, "make_demos")

    def env_problem(name):
        if name in SAFETY_TASKS:
            return None
        if name in MUJOCO_ENVS:
            expert = Path(str(cfg.get("expert_dir", "experts"))) / f"{name}.pt"
            snapshot = Path(str(cfg.mujoco.snapshot_dir).format(task=name))
            # the snapshot's replay is optional: without it medium-replay is not made (make_demos warns)
            needed = (expert,) if cfg.mujoco.get("only_demonstrations") else (expert, snapshot / "policy.pt")
            missing = [str(p) for p in needed if not p.exists()]
            if missing:
                return f"missing {missing} (train the expert: python recipes/train_expert.py env.name={name})"
            replay = snapshot / "replay"  # read for medium-replay when it exists: checked now, not after other envs
            problem = pool_problem(replay, obs_dim=MUJOCO_ENVS[name].obs_dim) if replay.exists() else None
            return f"the snapshot's replay: {problem}" if problem else None
        problem = _classic(name)
        if problem:
            return f"{problem} (or a Safety task: {sorted(SAFETY_TASKS)})"
        expert = Path(str(cfg.get("expert_dir", "experts"))) / f"{name}.pt"
        if not expert.exists():
            return f"no expert checkpoint at {expert} (train it: python recipes/train_expert.py env.name={name})"
        return None

    c.entries("envs", env_problem)
    c.integer("num_trajectories", 1)
    c.seed("seed")
    c.integer("mujoco.dataset_steps", 1)
    c.choice("mujoco.expert_mode", ["random", "deterministic"])
    c.boolean("mujoco.only_demonstrations")
    c.boolean("mujoco.demonstrations", optional=True)
    c.entries("mujoco.datasets", lambda k: None if k in D4RL_DATASETS else f"must be one of {list(D4RL_DATASETS)}",
              optional=True)
    c.output_dir("out_dir")
    c.output_dir("mujoco.dataset_dir")
    c.raise_if_any()


def check_safety_reward_sac(cfg) -> None:
    """``recipes/config/safety_reward_sac.yaml``: every problem at once, including a missing posterior
    (``posteriors_dir/<task>/seed<k>/qvirl``, made by ``recipes/safety_online.py``)."""
    from torchrl_qvirl.envs.safety import check_safety_task_name

    c = recipe_checker(cfg, "safety_reward_sac")
    c.valid("env.name", check_safety_task_name)
    c.choice("env.action_box", ("posterior", "env"), optional=True)
    c.seed_entries("seeds")
    agents = cfg.get("agents") or {}
    if not agents:
        c.problem("agents: give at least one `name: kappa` (kappa >= 0 of mu_R - kappa sigma_R)")
    for name, kappa in agents.items():
        c.number(f"agents.{name}", 0)
    sac = dict(cfg.get("sac") or {})
    known = {f.name for f in fields(SACConfig)}
    if set(sac) - known:
        c.problem(f"sac: unknown keys {sorted(set(sac) - known)} (known: {sorted(known)})")
    else:
        c.valid("sac", lambda _: SACConfig(**sac))
    name = cfg.get("env", {}).get("name")
    for seed in cfg.get("seeds") or []:
        folder = Path(str(cfg.get("posteriors_dir"))) / str(name) / f"seed{seed}" / "qvirl"
        if not (folder / "model.json").exists():
            c.problem(f"no posterior at {folder} (train it: python recipes/safety_online.py env.name={name} seed={seed} "
                      f"models_dir={cfg.get('posteriors_dir')})")
    for key in ("score.episodes", "eval.episodes", "threads"):
        c.integer(key, 1)
    c.seed("score.seed")
    c.seed("eval.seed")
    c.integer("eval.max_steps", 1, allow_none=True)
    c.choice("logger.backend", ("wandb", "csv", "tensorboard", "none"))
    c.boolean("progress")
    c.output_dir("results_dir")
    c.output_dir("models_dir")
    c.checkpointing()
    c.raise_if_any()
