"""Recipe configs are checked before any work, and every problem is reported at once."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from torchrl_qvirl.trainers.config_check import ConfigChecker, ConfigError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import classic_control_utils  # noqa: E402
import safety_utils  # noqa: E402


def _config(name, *overrides):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / f"{name}.yaml")
    if name == "safety_online_paper":
        cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml"), cfg)
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))


@pytest.mark.parametrize("name", ["safety_online", "safety_online_paper"])
def test_committed_safety_configs_pass(name, monkeypatch):
    monkeypatch.chdir(ROOT)
    safety_utils.check_config(_config(name))


def test_committed_classic_config_passes(monkeypatch):
    monkeypatch.chdir(ROOT)
    classic_control_utils.check_config(_config("classic_control"))


def test_safety_config_lists_every_problem_at_once(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    bad = {
        "train.iterations=-5": "train.iterations=-5: must be in [1, inf]",
        "loss.kl=bogus": "loss.kl='bogus': must be one of ['full', 'meanfield']",
        "actor.quantile=1.5": "actor.quantile=1.5: must be in (0, 1)",
        f"demos.dir={a_file}": "demos.dir=", "demos.num_trajectories=0": "demos.num_trajectories=0",
        "train.collect_every=0": "train.collect_every=0", "train.lr=abc": "train.lr='abc': must be a finite number",
        "eval.episodes=0": "eval.episodes=0", f"results_dir={a_file}/sub": "results_dir=",
        "env.name=SafetyPointNowhere1-v0": "env.name='SafetyPointNowhere1-v0': unsupported Safety Gymnasium task",
        "model.num_cells=[128,0]": "model.num_cells[1]=0", "loss.contrast_boundary_prob=2": "loss.contrast_boundary_prob=2",
        "progress=maybe": "progress='maybe': must be true or false",
    }
    with pytest.raises(ConfigError) as err:
        safety_utils.check_config(_config("safety_online", *bad))
    text = str(err.value)
    assert f"{len(bad)} config problem(s)" in text
    for message in bad.values():
        assert message in text


def test_classic_config_lists_every_problem_at_once(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    bad = {
        "envs=[CartPole-v1,NoSuchEnv-v0]": "envs[1]='NoSuchEnv-v0': Unsupported classic-control env",
        "methods=[qvirl,qvirll]": "methods[1]='qvirll': must be one of",
        "num_trajectories=[1,0]": "num_trajectories[1]=0", "eval_episodes=0": "eval_episodes=0",
        "train.iterations=-5": "train.iterations=-5", "train.lr=abc": "train.lr='abc'",
        "results_path=README.md/out.json": "README.md is a file", "train.gamma=1.0": "train.gamma=1.0: must be in [0, 1)",
        "train.iteration=5": "train: unknown keys ['iteration']",
        "held_out.trajectories=-1": "held_out.trajectories=-1", "held_out.every=0": "held_out.every=0",
        "held_out.methods=[bc,dqn]": "held_out.methods[1]='dqn': must be one of",
    }
    with pytest.raises(ConfigError) as err:
        classic_control_utils.check_config(_config("classic_control", *bad))
    for message in bad.values():
        assert message in str(err.value)


def test_classic_config_needs_each_envs_pool(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    with pytest.raises(ConfigError, match=r"envs\[0\]='Acrobot-v1': no demonstration pool at .*make_demos"):
        classic_control_utils.check_config(_config("classic_control", "envs=[Acrobot-v1]", f"demo_dir={tmp_path}"))


def test_checker_types_are_strict():
    cfg = OmegaConf.create({"a": True, "b": float("nan"), "c": 2.5, "d": [1, "x"], "e": "s"})
    c = ConfigChecker(cfg, "t")
    c.integer("a")          # a bool is not an integer
    c.number("b")           # NaN is not a finite number
    c.integer("c")
    c.int_entries("d", 1)
    c.int_entries("e")      # a string is not a list
    c.integer("missing")
    c.integer("optional_missing", optional=True)
    with pytest.raises(ConfigError) as err:
        c.raise_if_any()
    assert "6 config problem(s)" in str(err.value)
    for part in ("a=True", "b=nan", "c=2.5", "d[1]='x'", "e='s': must be a list", "missing: missing"):
        assert part in str(err.value)


def test_recipe_stops_before_any_work(tmp_path):
    demos = tmp_path / "demos"
    proc = subprocess.run([sys.executable, "recipes/safety_online.py", "train.iterations=-5", "eval.episodes=0",
                           f"demos.dir={demos}", f"results_dir={tmp_path / 'results'}", "logger.backend=none",
                           "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "2 config problem(s), nothing was run" in proc.stderr
    assert not demos.exists() and not (tmp_path / "results").exists()


def test_boundary_prob_auto_is_the_demonstrations_face_share(monkeypatch):
    import torch
    from tensordict import TensorDict
    from torchrl.data import Bounded

    monkeypatch.chdir(ROOT)
    safety_utils.check_config(_config("safety_online", "loss.contrast_boundary_prob=auto", "actor.boundary_prob=auto"))
    demos = TensorDict(action=torch.tensor([[1.0, 0.2], [1.0, -1.0], [0.5, 0.0], [-1.0, 0.3]]), batch_size=[4])
    prob = safety_utils.boundary_prob("auto", demos, Bounded(-1.0, 1.0, shape=(2,)))
    torch.testing.assert_close(prob, torch.tensor([0.75, 0.25]))
    assert safety_utils.boundary_prob(0.5, demos, None) == 0.5
    inside = TensorDict(action=torch.tensor([[0.01, -0.02], [0.0, 0.03]]), batch_size=[2])
    from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss

    zero = safety_utils.boundary_prob("auto", inside, Bounded(-1.0, 1.0, shape=(2,)))
    torch.testing.assert_close(zero, torch.zeros(2))
    loss = QVIRLLoss(QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8,)),
                     contrast=ContrastActions(action_spec=Bounded(-1.0, 1.0, shape=(2,)), contrast_boundary_prob=zero))
    assert loss.contrast_boundary_prob == 0.0  # never on a face: exactly the uniform draws, no extra RNG draws


def test_a_resumed_run_logs_into_the_same_wandb_run(tmp_path):
    from torchrl_qvirl.record import make_logger

    cfg = _config("safety_online", f"checkpoint.dir={tmp_path / 'ckpt'}")
    first, again = safety_utils.logger_run_id(cfg), safety_utils.logger_run_id(cfg)
    assert first == again and len(first) == 16
    assert safety_utils.logger_run_id(_config("safety_online")) is None
    logger = make_logger("wandb", "t", log_dir=tmp_path / "logs", mode="offline", run_id=first)
    try:
        assert logger.experiment.id == first
    finally:
        import wandb

        wandb.finish()


def _small(name, *overrides):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / f"{name}.yaml")
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))


def test_small_recipe_configs_pass_and_list_every_problem(monkeypatch, tmp_path):
    import config_checks

    monkeypatch.chdir(ROOT)
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "train_expert.yaml")
    config_checks.check_train_expert(OmegaConf.merge(cfg, {"hydra": None}))
    config_checks.check_gridworld(_small("gridworld"))
    config_checks.check_make_demos(_small("make_demos"))
    a_file = tmp_path / "f"
    a_file.write_text("x")
    with pytest.raises(ConfigError, match="NoSuchEnv-v0.*no entry under presets"):
        config_checks.check_train_expert(OmegaConf.merge(cfg, OmegaConf.from_dotlist(["env.name=NoSuchEnv-v0"])))
    with pytest.raises(ConfigError) as err:
        config_checks.check_train_expert(OmegaConf.merge(cfg, OmegaConf.from_dotlist(
            ["collector.eps_end=2", "loss.gamma=1.0", f"output.results={a_file}/r.json", "checkpoint.every=0"])))
    for fragment in ("collector.eps_end=2", "loss.gamma=1.0", "output.results=", "checkpoint.every=0"):
        assert fragment in str(err.value), str(err.value)
    with pytest.raises(ConfigError) as err:
        config_checks.check_gridworld(_small("gridworld", "experiment=d3", "kl=meanfield", "reward_parameterization=state",
                                             "iterations=0"))
    for fragment in ("experiment='d3'", "needs kl=full", "iterations=0"):
        assert fragment in str(err.value), str(err.value)
    with pytest.raises(ConfigError) as err:
        config_checks.check_make_demos(_small("make_demos", "envs=[CartPole-v1,Pong-v5]", "expert_dir=nowhere",
                                              "num_trajectories=0"))
    for fragment in ("no expert checkpoint at nowhere/CartPole-v1.pt", "Pong-v5", "num_trajectories=0"):
        assert fragment in str(err.value), str(err.value)
    # MuJoCo: the expert and the medium snapshot's policy are needed, its replay is not (medium-replay is then skipped)
    snap = tmp_path / "snap"
    (tmp_path / "experts").mkdir()
    (tmp_path / "experts" / "Hopper-v4.pt").write_text("x")
    mujoco = ("envs=[Hopper-v4]", f"expert_dir={tmp_path / 'experts'}", f"mujoco.snapshot_dir={snap}")
    with pytest.raises(ConfigError, match=r"envs\[0\]='Hopper-v4': missing \['.*snap/policy.pt'\]"):
        config_checks.check_make_demos(_small("make_demos", *mujoco))
    config_checks.check_make_demos(_small("make_demos", *mujoco, "mujoco.only_demonstrations=true"))
    snap.mkdir()
    (snap / "policy.pt").write_text("x")
    config_checks.check_make_demos(_small("make_demos", *mujoco))  # no replay/: accepted


RECIPE_CHECKS = {
    "safety_online": ("safety_utils", "check_config"),
    "classic_control": ("classic_control_utils", "check_config"),
    "mujoco_offline": ("mujoco_offline_utils", "check_config"),
    "mujoco_iql": ("mujoco_iql_utils", "check_config"),
    "reward_transfer": ("reward_transfer_utils", "check_config"),
    "gridworld": ("config_checks", "check_gridworld"),
    "make_demos": ("config_checks", "check_make_demos"),
    "train_expert": ("config_checks", "check_train_expert"),
    "safety_reward_sac": ("config_checks", "check_safety_reward_sac"),
}


@pytest.mark.parametrize("recipe", sorted(RECIPE_CHECKS))
def test_every_recipe_refuses_keys_its_config_does_not_know(recipe, monkeypatch):
    """A key added with hydra's `+` (a typo of a real one) is refused with the nearest valid name, not ignored."""
    import importlib

    import config_checks

    monkeypatch.chdir(ROOT)
    module, name = RECIPE_CHECKS[recipe]
    check = getattr(importlib.import_module(module), name)
    cfg = config_checks.config_schema(recipe)
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    section = next(k for k, v in cfg.items() if hasattr(v, "keys") and len(v) and k != "seabo")  # seabo: free-form
    key = next(iter(cfg[section].keys()))
    bad = OmegaConf.merge(cfg, OmegaConf.create({section: {key + "x": 1}, "no_such_option": 3}))
    with pytest.raises(ConfigError) as err:
        check(bad)
    text = str(err.value)
    assert f"{section}.{key}x: unknown key (did you mean {section}.{key}?)" in text, text
    assert "no_such_option: unknown key" in text, text


# ------------------------------------------------------------------ every input pool, before any training
def _pool(path: Path, obs_dim: int, n: int = 6) -> Path:
    """A small demonstration pool (tensordict memmap, the layout recipes/make_demos.py writes)."""
    import torch
    from tensordict import TensorDict

    flags = torch.zeros(n, 1, dtype=torch.bool)
    flags[-1] = True
    td = TensorDict(observation=torch.randn(n, obs_dim), action=torch.zeros(n, dtype=torch.long),
                    traj_id=torch.zeros(n, dtype=torch.long), step=torch.arange(n),
                    next=TensorDict(observation=torch.randn(n, obs_dim), reward=torch.zeros(n, 1), terminated=flags,
                                    truncated=torch.zeros(n, 1, dtype=torch.bool), done=flags, batch_size=[n]),
                    batch_size=[n])
    td.memmap(prefix=str(path), num_threads=0)
    return path


def _truncate(file: Path) -> None:
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])


def test_classic_recipes_check_every_envs_pool_before_training(tmp_path, monkeypatch):
    """The pool of the second env (corrupt, or another env's) was found only after the first env trained
    (the check saw that the folder exists); both classic recipes now read each pool's metadata first."""
    import reward_transfer_utils

    monkeypatch.chdir(ROOT)
    _pool(tmp_path / "CartPole-v1", 4)
    _truncate(_pool(tmp_path / "Acrobot-v1", 6) / "next" / "observation.memmap")
    _pool(tmp_path / "LunarLander-v2", 4)  # CartPole's observations, not LunarLander's 8
    envs = "envs=[CartPole-v1,Acrobot-v1,LunarLander-v2]"
    for check in (classic_control_utils.check_config, reward_transfer_utils.check_config):
        name = "classic_control" if check is classic_control_utils.check_config else "reward_transfer"
        with pytest.raises(ConfigError) as err:
            check(_config(name, envs, f"demo_dir={tmp_path}"))
        text = str(err.value)
        assert "envs[0]" not in text, text
        assert (f"envs[1]='Acrobot-v1': corrupt pool: {tmp_path / 'Acrobot-v1' / 'next' / 'observation.memmap'}: "
                "72 bytes, expected 144") in text, text
        assert (f"envs[2]='LunarLander-v2': pool {tmp_path / 'LunarLander-v2'}: observations of shape [4], the env's "
                "are [8] (a pool of another env?) (remake it: python recipes/make_demos.py envs=[LunarLander-v2])") in text, text
    (tmp_path / "CartPole-v1" / "meta.json").write_text("{not json")
    with pytest.raises(ConfigError, match=r"envs\[0\]='CartPole-v1': corrupt pool: .*meta.json: unreadable memmap metadata"):
        classic_control_utils.check_config(_config("classic_control", "envs=[CartPole-v1]", f"demo_dir={tmp_path}"))


def test_mujoco_recipes_check_every_pool_and_dataset_before_training(tmp_path, monkeypatch):
    """mujoco_offline returned the first missing input of a task only and never looked inside one;
    mujoco_iql saw that the dataset folder exists. Now every expert pool and dataset of every task is
    checked from its metadata, and every problem is listed."""
    import mujoco_iql_utils
    import mujoco_offline_utils

    monkeypatch.chdir(ROOT)
    experts, data = tmp_path / "demos", tmp_path / "datasets"
    _pool(experts / "Hopper-v4", 11)
    _pool(experts / "HalfCheetah-v4", 17)
    _pool(data / "Hopper-v4-medium", 11)
    _pool(data / "Hopper-v4-medium-replay", 17)  # another task's dataset
    _pool(data / "HalfCheetah-v4-medium", 17)
    (_pool(data / "HalfCheetah-v4-medium-replay", 17) / "action.memmap").unlink()
    with pytest.raises(ConfigError) as err:
        mujoco_offline_utils.check_config(_config(
            "mujoco_offline", "tasks=[Hopper-v4,HalfCheetah-v4]", "datasets=[medium,medium-replay]",
            f"expert_dir={experts}", f"dataset_dir={data}"))
    text = str(err.value)
    assert "tasks[0]='Hopper-v4': medium-replay dataset: pool " in text and "observations of shape [17], the env's are [11]" in text, text
    assert (f"tasks[1]='HalfCheetah-v4': medium-replay dataset: corrupt pool: {data / 'HalfCheetah-v4-medium-replay' / 'action.memmap'}: "
            "missing") in text, text
    mujoco_offline_utils.check_config(_config("mujoco_offline", "tasks=[Hopper-v4,HalfCheetah-v4]", "datasets=[medium]",
                                              f"expert_dir={experts}", f"dataset_dir={data}"))
    with pytest.raises(ConfigError, match=r"dataset: corrupt pool: .*action.memmap: missing .*make_demos"):
        mujoco_iql_utils.check_config(_config("mujoco_iql", "task=HalfCheetah-v4", "dataset=medium-replay",
                                              f"dataset_dir={data}"))
    _truncate(experts / "Hopper-v4" / "observation.memmap")
    with pytest.raises(ConfigError, match=r"demonstration=expert_pool: corrupt pool: .*observation.memmap: 132 bytes, expected 264"):
        mujoco_iql_utils.check_config(_config("mujoco_iql", "task=Hopper-v4", "dataset=medium", "demonstration=expert_pool",
                                              f"dataset_dir={data}", f"expert_dir={experts}"))


# ------------------------------------------------------------------ seeds
def _seed_keys(cfg, prefix=""):
    """Every ``seed``/``*_seed`` key of a config and every ``seeds`` list (the counts named seeds excluded)."""
    for key, value in cfg.items():
        path = f"{prefix}{key}"
        if hasattr(value, "items"):
            yield from _seed_keys(value, path + ".")
        elif key == "seed" or str(key).endswith("_seed") or (key == "seeds" and hasattr(value, "__len__")):
            yield path, value


@pytest.mark.parametrize("recipe", sorted(RECIPE_CHECKS))
def test_every_recipe_refuses_negative_seeds(recipe, monkeypatch):
    """``python recipes/safety_online.py seed=-1`` failed only after BC trained (the env refused the seed);
    every recipe's check now refuses a negative seed, and a seed beyond numpy's 2**32 - 1."""
    import importlib

    import config_checks

    monkeypatch.chdir(ROOT)
    module, name = RECIPE_CHECKS[recipe]
    check = getattr(importlib.import_module(module), name)
    cfg = config_checks.config_schema(recipe)
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    keys = list(_seed_keys(cfg))
    assert keys, recipe
    overrides = {}
    for key, value in keys:
        overrides[key] = [0, -1] if key.endswith("seeds") else -1
    bad = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}" for k, v in overrides.items()]))
    with pytest.raises(ConfigError) as err:
        check(bad)
    text = str(err.value)
    rule = "a seed must be an integer in [0, 4294967295] (gymnasium and numpy refuse negative seeds)"
    for key in overrides:
        shown = f"{key}[1]=-1" if key.endswith("seeds") else f"{key}=-1"
        assert f"{shown}: {rule}" in text, (key, text)
    first, _ = keys[0]
    huge = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{first}={[2**32] if first.endswith('seeds') else 2**32}"]))
    with pytest.raises(ConfigError, match="4294967296.*a seed must be an integer"):
        check(huge)
