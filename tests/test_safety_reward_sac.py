"""recipes/safety_reward_sac.py (SAC on the reward posterior): config checks and a tiny end-to-end run."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_qvirl.trainers.config_check import ConfigError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import config_checks  # noqa: E402

TASK = "SafetyPointGoal1-v0"


def _config(*overrides):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_reward_sac.yaml")
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))


def _save_untrained_posterior(folder: Path, seed: int, box: float | None = None):
    """A valid (untrained) continuous posterior over the task's specs, where safety_online saves one; ``box``:
    learned in [-box, box] (as safety_online's env.action_box=demonstrations), else in the env's box."""
    from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss, save_model
    from torchrl_qvirl.envs.safety import make_safety_env
    from torchrl_qvirl.modules.action_box import box_spec

    env = make_safety_env(TASK)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    spec = env.action_spec if box is None else box_spec(-box * torch.ones(act_dim), box * torch.ones(act_dim), env.action_spec)
    loss = QVIRLLoss(QVIRLEncoder.mlp(obs_dim, None, action_dim=act_dim, num_cells=(16,)), gamma=0.99,
                     contrast=ContrastActions(action_spec=spec, num_contrast_actions=8, num_next_candidates=8))
    save_model(folder / TASK / f"seed{seed}" / "qvirl", loss, action_spec=env.action_spec)
    return loss


def test_sac_acts_in_the_box_the_posterior_learned_its_reward_in(tmp_path):
    """env.action_box=posterior (default): a posterior learned in a narrow box gets an env advertising that box
    (the SAC actor and the random warm-up act inside it); one learned in the env's box gets the env unchanged."""
    from safety_reward_sac import posterior_box_env

    from torchrl_qvirl.envs import ActionBox

    narrow = _save_untrained_posterior(tmp_path / "narrow", 0, box=0.04)
    env = posterior_box_env(TASK, narrow, seed=0)
    assert torch.equal(env.action_spec.space.high, narrow.action_high) and float(narrow.action_high.max()) == pytest.approx(0.04)
    actions = env.rollout(20)["action"]
    assert float(actions.abs().max()) <= 0.04 + 1e-7
    wide = _save_untrained_posterior(tmp_path / "wide", 0)
    assert not any(isinstance(t, ActionBox) for t in posterior_box_env(TASK, wide).transform)
    assert not any(isinstance(t, ActionBox) for t in posterior_box_env(TASK, None).transform)


def test_config_lists_every_problem_at_once(tmp_path):
    cfg = _config(f"posteriors_dir={tmp_path}", "sac.utd_ratio=0", "agents.SAC-RA=-1", "score.episodes=0",
                  "env.name=SafetyAntGoal9-v0")
    with pytest.raises(ConfigError) as err:
        config_checks.check_safety_reward_sac(cfg)
    text = str(err.value)
    for fragment in ("utd_ratio must be > 0", "agents.SAC-RA=-1", "score.episodes=0", "SafetyAntGoal9-v0",
                     f"no posterior at {tmp_path}/SafetyAntGoal9-v0/seed0/qvirl (train it: python recipes/safety_online.py"):
        assert fragment in text, (fragment, text)
    _save_untrained_posterior(tmp_path, 0)
    for seed in (1, 2):
        _save_untrained_posterior(tmp_path, seed)
    config_checks.check_safety_reward_sac(_config(f"posteriors_dir={tmp_path}"))  # the committed config passes


@pytest.mark.slow  # two tiny SAC runs on the MuJoCo-backed task (~1 min)
def test_safety_reward_sac_end_to_end(tmp_path):
    _save_untrained_posterior(tmp_path / "posteriors", 0)
    cmd = [sys.executable, "recipes/safety_reward_sac.py", "seeds=[0]", f"posteriors_dir={tmp_path / 'posteriors'}",
           "sac.total_frames=600", "sac.init_random_frames=200", "sac.frames_per_batch=200",
           "sac.eval_interval_frames=200", "sac.num_cells=[16]", "sac.batch_size=32", "score.episodes=1",
           "eval.episodes=2", "eval.max_steps=50", "progress=false", f"results_dir={tmp_path / 'results'}",
           f"models_dir={tmp_path / 'models'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "results" / f"{TASK}_seed0.json").read_text())
    assert set(out["table"]) == {"SAC-mean", "SAC-RA"}
    for agent, row in out["table"].items():
        assert len(row["episode_reward"]) == 2 and row["mean_cost"] >= 0
        run = out["runs"][agent]
        assert run["frames"] == 600 and [h["frames"] for h in run["score_history"]] == [200, 400, 600]
        assert (tmp_path / "models" / TASK / "seed0" / f"{agent}.pt").stat().st_size > 0
    assert out["runs"]["SAC-RA"]["mode"] == "lcb" and out["runs"]["SAC-mean"]["mode"] == "mean"
    table = (tmp_path / "results" / f"{TASK}.md").read_text()
    assert "| SafetyPointGoal1-v0 | SAC-RA |" in table and "Seeds [0]" in table
