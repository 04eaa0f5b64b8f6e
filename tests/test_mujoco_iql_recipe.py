"""recipes/mujoco_iql.py end to end on a small generated Hopper-v4 dataset: labels, reward recovery, BC and
the IQL members, then the same command again resumes every part from its checkpoint and saved labels."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from test_mujoco_offline import _pool  # noqa: E402


@pytest.mark.slow
def test_recipe_end_to_end_then_resumes(tmp_path):
    _pool(tmp_path / "datasets" / "Hopper-v4-medium", seed=10, num=6)
    cmd = [sys.executable, "recipes/mujoco_iql.py", "task=Hopper-v4", "dataset=medium", "seeds=[0,1]",
           "rewards=[qvirl_mean,qvirl_lcb,seabo,true_reward,constant]", "qvirl.iterations=20",
           "qvirl.num_contrast_actions=8", "qvirl.batch_size=16", "qvirl.kl_batch_size=16", "iql.iterations=30",
           "iql.batch_size=16", "iql.num_cells=[16,16]", "bc.iterations=20", "eval.episodes=1", "eval.every=15",
           "progress=false", f"dataset_dir={tmp_path / 'datasets'}", f"labels_dir={tmp_path / 'labels'}",
           f"models_dir={tmp_path / 'models'}", f"results_dir={tmp_path / 'out'}", f"checkpoint.dir={tmp_path / 'ckpt'}",
           "checkpoint.every=10"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "out" / "Hopper-v4-medium.json").read_text())
    assert set(out["iql"]) == {f"{r}/seed{s}" for r in ("qvirl_mean", "qvirl_lcb", "seabo", "true_reward", "constant")
                               for s in (0, 1)}
    for key, member in out["iql"].items():
        assert [it for it, _ in member["curve"]] == [15, 30] and len(member["returns"]) == 1
    labels = out["labels"]
    assert labels["true_reward/seed0"]["recovery"]["transition_spearman"] == pytest.approx(1.0)
    assert labels["seabo/seed0"]["scale"] == 1.0 and labels["qvirl_mean/seed0"]["scale"] > 0
    assert labels["qvirl_lcb/seed0"]["provenance"]["kappa"] == pytest.approx(1.2816, abs=1e-3)
    assert out["provenance"]["commit"] and out["demonstrations"]["seed0"]["transitions"] > 0
    assert (tmp_path / "labels" / "Hopper-v4-medium" / "dataset_top" / "qvirl_mean-seed1.pt").exists()
    lines = (tmp_path / "out" / "Hopper-v4-medium.progress.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [15, 30]
    assert (tmp_path / "models" / "Hopper-v4-medium" / "dataset_top" / "seed1" / "qvirl").exists()
    # the same command: labels loaded, posteriors and IQL restored from their checkpoints, the same scores
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    second = json.loads((tmp_path / "out" / "Hopper-v4-medium.json").read_text())
    assert second["iql_timing"]["resumed_from"] == 30
    assert second["iql"] == out["iql"] and second["bc"] == out["bc"]
    assert {k: v["recovery"] for k, v in second["labels"].items()} == {k: v["recovery"] for k, v in labels.items()}
    # the tables read the result (and a run in progress through its progress file)
    table = subprocess.run([sys.executable, "scripts/make_mujoco_iql_table.py", str(tmp_path / "out" / "Hopper-v4-medium.json"),
                            "--out", str(tmp_path / "t.md")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert table.returncode == 0, table.stderr[-3000:]
    text = (tmp_path / "t.md").read_text()
    assert "| Hopper-v4 | medium | 1.00" not in text  # the recovery table has no true-reward column
    assert text.count("| Hopper-v4 | medium |") == 2 and "(2)" in text
    done = json.loads((tmp_path / "out" / "Hopper-v4-medium.json").read_text())
    done["iql"] = {}
    (tmp_path / "running.json").write_text(json.dumps(done))
    (tmp_path / "running.progress.jsonl").write_text(
        (tmp_path / "out" / "Hopper-v4-medium.progress.jsonl").read_text().splitlines()[0] + "\n")
    table = subprocess.run([sys.executable, "scripts/make_mujoco_iql_table.py", str(tmp_path / "running.json")],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert table.returncode == 0 and "(2) at 15 of 30 steps" in table.stdout, table.stdout
