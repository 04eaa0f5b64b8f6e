"""recipes/mujoco_offline.py (Table 1): checks, the table, and a tiny end-to-end run on Hopper-v4 with a
small generated dataset."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_qvirl.data import save_demonstrations
from torchrl_qvirl.data.rollouts import collect_demonstrations
from torchrl_qvirl.envs.mujoco import make_mujoco_env
from torchrl_qvirl.experts.mujoco import make_sac_actor
from torchrl_qvirl.record.mujoco import mujoco_table_markdown, normalised_score
from torchrl_qvirl.trainers.config_check import ConfigError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import mujoco_offline_utils  # noqa: E402


def _pool(path: Path, seed: int, num: int):
    torch.manual_seed(seed)
    actor = make_sac_actor("Hopper-v4", num_cells=(8,))  # an untrained policy: short episodes (it falls)
    pool, _ = collect_demonstrations(lambda: make_mujoco_env("Hopper-v4"), actor, num, seed=seed, max_steps=200,
                                     progress=False)
    env = make_mujoco_env("Hopper-v4")
    save_demonstrations(pool, path, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    return pool


def test_normalised_score_and_table():
    assert normalised_score(3234.3, -20.272305, 3234.3) == pytest.approx(100.0)
    assert normalised_score(-20.272305, -20.272305, 3234.3) == pytest.approx(0.0)
    rows = [{"task": "Hopper-v4", "dataset": "medium", "QVIRL": {"normalised_d4rl": [50.0, 70.0]},
             "BC": {"normalised_d4rl": [40.0, 40.0]}}]
    table = mujoco_table_markdown({"command": "python x", "rows": rows})
    assert "| Hopper-v4 | medium | 60.0 ± 10.0 | 40.0 ± 0.0 | 79.8 ± 2.3 | 80.9 ± 3.2 |" in table
    assert "not D4RL's" in table and "| total (1 rows) | | 60.0 | 40.0 | – | – |" in table


def test_config_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "mujoco_offline.yaml")
    cfg.pop("defaults")
    cfg.pop("hydra")
    bad = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"expert_dir={tmp_path}", "datasets=[medium,expert]",
                                                       "qvirl.expert_kl_proportion=2", "seeds=0"]))
    bad.tasks = ["Hopper-v4", "Ant-v4"]
    with pytest.raises(ConfigError) as err:
        mujoco_offline_utils.check_config(bad)
    for fragment in ("no expert pool at", "Ant-v4", "datasets[1]='expert'", "qvirl.expert_kl_proportion=2", "seeds=0"):
        assert fragment in str(err.value), str(err.value)


@pytest.mark.slow
def test_recipe_end_to_end_on_a_small_generated_dataset(tmp_path):
    _pool(tmp_path / "demos" / "Hopper-v4", seed=0, num=2)
    _pool(tmp_path / "datasets" / "Hopper-v4-medium", seed=10, num=6)
    cmd = [sys.executable, "recipes/mujoco_offline.py", "tasks=[Hopper-v4]", "datasets=[medium]", "seeds=2",
           "qvirl.iterations=30", "qvirl.num_contrast_actions=8", "qvirl.batch_size=16", "qvirl.kl_batch_size=16",
           "actor.num_candidates=8", "bc.iterations=30", "eval.episodes=2", "progress=false",
           f"expert_dir={tmp_path / 'demos'}", f"dataset_dir={tmp_path / 'datasets'}", f"models_dir={tmp_path / 'models'}",
           f"results_path={tmp_path / 'r.json'}", f"table_path={tmp_path / 't.md'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "r.json").read_text())
    (row,) = out["rows"]
    assert row["task"] == "Hopper-v4" and row["dataset"] == "medium" and row["unlabelled_transitions"] > 0
    for method in ("QVIRL", "BC"):
        assert len(row[method]["returns"]) == 2 and all(len(r) == 2 for r in row[method]["returns"])
        assert len(row[method]["normalised_d4rl"]) == 2
    assert "| Hopper-v4 | medium |" in (tmp_path / "t.md").read_text()
    from torchrl_qvirl import load_model

    assert load_model(tmp_path / "models" / "Hopper-v4-medium" / "seed1" / "qvirl", env=make_mujoco_env("Hopper-v4")).continuous
