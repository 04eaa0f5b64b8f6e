"""recipes/reward_transfer.py: its config checks, its report, and a tiny end-to-end run (slow)."""
from __future__ import annotations

import json
import subprocess
import tempfile
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from torchrl_qvirl.paper.reward_transfer import (
    plot_reward_transfer,
    reward_transfer_table,
    summarise_transfer,
    transfer_goal_met,
)
from torchrl_qvirl.trainers.config_check import ConfigError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import reward_transfer_utils  # noqa: E402


def _config(*overrides):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "reward_transfer.yaml")
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))


def test_committed_config_passes(monkeypatch):
    monkeypatch.chdir(ROOT)
    reward_transfer_utils.check_config(_config())


def test_config_lists_every_problem_at_once(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = _config("reward.mode=median", "seeds=0", "qvirl.gamma=1.0", "dqn.CartPole-v1.frames_per_batch=100",
                  "dqn.Acrobot-v1.bogus=1", "score.episodes=0")
    cfg.envs = ["CartPole-v1", "Acrobot-v1", "LunarLander-v2", "NoSuchEnv-v0"]
    with pytest.raises(ConfigError) as err:
        reward_transfer_utils.check_config(cfg)
    text = str(err.value)
    for fragment in ("reward.mode='median'", "seeds=0", "qvirl.gamma=1.0", "must be a multiple of num_envs",
                     "dqn.Acrobot-v1: unknown keys ['bogus']", "no dqn.LunarLander-v2 section", "NoSuchEnv-v0",
                     "score.episodes=0"):
        assert fragment in text, (fragment, text)


def test_summary_and_goals():
    runs = [{"seed": s, "true_return": r, "learned_return": 1.0, "selected_at_frames": 10, "qvirl_apprentice_return": 490.0}
            for s, r in enumerate([500.0, 470.0, 480.0])]
    summary = summarise_transfer(runs, expert_return=500.0, random_return=20.0)
    assert summary["true_return"]["mean"] == pytest.approx(483.3333, abs=1e-3)
    assert summary["true_return"]["sem"] == pytest.approx(8.8192, abs=1e-3)
    assert summary["normalised_score"] == pytest.approx(100 * (483.3333 - 20) / 480, abs=1e-3)
    assert transfer_goal_met("CartPole-v1", 476.0, 500.0) and not transfer_goal_met("CartPole-v1", 474.0, 500.0)
    assert transfer_goal_met("Acrobot-v1", -87.0, -80.0) and not transfer_goal_met("Acrobot-v1", -89.0, -80.0)
    table = reward_transfer_table({"command": "python x", "envs": {"CartPole-v1": summary}})
    assert "| CartPole-v1 | 483.3 ± 8.8 (3 seeds) |" in table and "| yes |" in table
    for run in runs:
        run["score_history"] = [{"frames": 10, "score": 1.0}, {"frames": 20, "score": 1.5}]
    with tempfile.TemporaryDirectory() as folder:
        assert plot_reward_transfer({"envs": {"CartPole-v1": summary}}, Path(folder) / "p.png").stat().st_size > 0
    with pytest.raises(ValueError, match="at least one run"):
        summarise_transfer([], expert_return=1.0, random_return=0.0)


@pytest.mark.slow
def test_reward_transfer_recipe_end_to_end(tmp_path):
    cmd = [sys.executable, "recipes/reward_transfer.py", "envs=[CartPole-v1]", "seeds=2", "num_trajectories=1",
           "qvirl.iterations=200", "dqn.CartPole-v1.total_frames=1024", "dqn.CartPole-v1.init_random_frames=256",
           "dqn.CartPole-v1.eval_interval_frames=512", "eval.episodes=3", "score.episodes=2", "progress=false",
           f"models_dir={tmp_path / 'models'}", f"results_path={tmp_path / 'rt.json'}", f"table_path={tmp_path / 'rt.md'}",
           f"plot_path={tmp_path / 'rt.png'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "rt.json").read_text())
    env = out["envs"]["CartPole-v1"]
    assert env["true_return"]["seeds"] == 2 and len(env["runs"]) == 2
    for run in env["runs"]:
        assert len(run["true_returns"]) == 3 and all(1.0 <= r <= 500.0 for r in run["true_returns"])
        assert [h["frames"] for h in run["score_history"]] == [512, 1024]  # scored on the learned reward
        assert run["selected_at_frames"] in (512, 1024)
    assert "CartPole-v1" in (tmp_path / "rt.md").read_text()
    assert (tmp_path / "rt.png").stat().st_size > 0
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs import make_classic_env
    from torchrl_qvirl.experts.classic import load_expert

    for seed in range(2):
        model = tmp_path / "models" / "CartPole-v1" / f"seed{seed}"
        assert load_model(model / "qvirl", env=make_classic_env("CartPole-v1")).saved_metadata["seed"] == seed
        load_expert(model / "dqn.pt")
