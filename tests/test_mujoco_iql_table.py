"""scripts/make_mujoco_iql_table.py on hand-made result files: the learning curves and the mean of the last
evaluations per member, and ``--into`` rewriting only the part of a page between its marker lines."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "make_mujoco_iql_table.py"


def _script():
    spec = importlib.util.spec_from_file_location("make_mujoco_iql_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _result(path: Path, reward: str, seed: int, curve: list[float]) -> Path:
    steps = [10 * (i + 1) for i in range(len(curve))]
    out = {"command": f"python recipes/mujoco_iql.py seeds=[{seed}] rewards=[{reward}]", "task": "Hopper-v4",
           "dataset": "medium", "config": {"iql": {"iterations": steps[-1]}},
           "labels": {f"{reward}/seed{seed}": {"recovery": {"transition_spearman": 0.5, "return_spearman": 0.25}}},
           "bc": {f"seed{seed}": {"normalised": 30.0 + seed}},
           "iql": {f"{reward}/seed{seed}": {"normalised": curve[-1], "curve": [list(x) for x in zip(steps, curve)]}}}
    path.write_text(json.dumps(out))
    return path


def test_curves_and_last_evaluations(tmp_path):
    files = [_result(tmp_path / "a.json", "seabo", 0, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
             _result(tmp_path / "b.json", "qvirl_mean", 1, [10.0, 20.0])]
    text = _script().markdown(_script().collect(files))
    assert "| IQL steps | QVIRL μ_R, seed 1 | SEABO (ours), seed 0 |" in text  # columns in the labels' order
    assert "| 20 | 20.0 | 2.0 |" in text and "| 30 | – | 3.0 |" in text
    # the last five of seabo's six evaluations: (2 + 3 + 4 + 5 + 6) / 5 = 4.0; qvirl_mean has two
    assert "SEABO (ours), seed 0 4.0 (20–60)" in text and "QVIRL μ_R, seed 1 15.0 (10–20)" in text
    assert "| Hopper-v4 | medium | 20.0 (1) | – | 6.0 (1) |" in text


def test_into_rewrites_only_between_markers(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Title\n\nset-up\n\n<!-- tables:begin -->\nold table\n<!-- tables:end -->\n\n## Reading\nkept\n")
    result = _result(tmp_path / "a.json", "seabo", 0, [1.0, 2.0])
    proc = subprocess.run([sys.executable, str(SCRIPT), str(result), "--into", str(page)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = page.read_text()
    assert text.startswith("# Title\n\nset-up\n\n<!-- tables:begin -->\n\n## Reward recovery")
    assert "old table" not in text and text.endswith("<!-- tables:end -->\n\n## Reading\nkept\n")
    again = subprocess.run([sys.executable, str(SCRIPT), str(result), "--into", str(page)], cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and page.read_text() == text  # idempotent


def test_into_refuses_a_page_without_markers(tmp_path):
    with pytest.raises(SystemExit, match="lacks the marker lines"):
        _script().replace_between_markers("# a page\n", "tables", name="page.md")
