"""Sweeps beyond one machine: the recipes run under hydra multirun with the stock launchers
(hydra-joblib-launcher locally, hydra-submitit-launcher for Slurm, exercised here through
submitit's local executor), one results file per job, merged into one table."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_qvirl.record import merge_results
from torchrl_qvirl.paper import classic_control_markdown

ROOT = Path(__file__).resolve().parents[1]
VENV_PYTHON = ROOT / ".venv" / "bin" / "python"
PYTHON = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
SWEPT = ("bc", "avril")


def tiny_sweep(tmp_path: Path, *launcher: str) -> tuple[subprocess.CompletedProcess, list[Path]]:
    """The cheapest real classic-control run (CartPole, one demo draw, 20 iterations, 2 evaluation
    episodes) swept over two methods with ``-m``; each job writes ``cc_<job.num>.json``."""
    cmd = [
        PYTHON, "recipes/classic_control.py", "-m", *launcher,
        f"methods=[{SWEPT[0]}],[{SWEPT[1]}]", "envs=[CartPole-v1]", "num_trajectories=[1]", "seeds=1",
        "train.iterations=20", "eval_episodes=2", "progress=false",
        f"results_path={tmp_path}/cc_${{hydra:job.num}}.json", f"plot_path={tmp_path}/cc_${{hydra:job.num}}.png",
        f"hydra.sweep.dir={tmp_path}/sweep", f"models_dir={tmp_path}/models_${{hydra:job.num}}",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc, [tmp_path / f"cc_{i}.json" for i in range(len(SWEPT))]


def check_parts(files: list[Path]) -> None:
    """Job i ran the i-th swept value and wrote only its own file."""
    for i, (path, method) in enumerate(zip(files, SWEPT)):
        part = json.loads(path.read_text())
        assert part["config"]["methods"] == [method]
        assert part["config"]["results_path"] == str(path)  # ${hydra:job.num} resolved per job
        assert [(r["env"], r["method"], r["seed"]) for r in part["records"]] == [("CartPole-v1", method, 0)]


def check_table(table: str) -> None:
    for method in SWEPT:
        rows = [line for line in table.splitlines() if line.startswith(f"| CartPole-v1 | {method.upper()} |")]
        assert len(rows) == 1, table
        assert rows[0].endswith("(1) |")  # one trained model in the 1-trajectory cell


@pytest.mark.slow
def test_submitit_local_sweep_merges_into_one_table(tmp_path):
    """hydra/launcher=submitit_local: the same launcher plugin as submitit_slurm, on this machine."""
    proc, files = tiny_sweep(tmp_path, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5")
    assert "Submitit 'local' sweep output dir" in proc.stdout + proc.stderr
    # submitit ran the jobs: one pickled result per job under the sweep dir
    assert len(list((tmp_path / "sweep" / ".submitit").glob("*/*_result.pkl"))) == len(SWEPT)
    check_parts(files)
    merged = merge_results(files)
    assert [p["file"] for p in merged["parts"]] == [str(f) for f in files]
    assert [r["method"] for r in merged["records"]] == list(SWEPT)
    assert [r["method"] for r in merged["runs"]] == list(SWEPT)
    assert set(merged["references"]) == {"CartPole-v1"}
    check_table(classic_control_markdown(merged))


@pytest.mark.slow
def test_joblib_sweep_merges_into_one_table(tmp_path):
    """hydra/launcher=joblib (two local processes), merged by the script the README names."""
    proc, files = tiny_sweep(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert "Joblib.Parallel(n_jobs=2" in proc.stdout + proc.stderr
    check_parts(files)
    table, plot = tmp_path / "cc.md", tmp_path / "cc.png"
    merge = subprocess.run([PYTHON, "scripts/replot_classic_control.py", *map(str, files), "--out", str(plot),
                            "--table", str(table)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert merge.returncode == 0, merge.stdout[-3000:] + merge.stderr[-3000:]
    assert f"({len(SWEPT)} trained models)" in merge.stdout
    check_table(table.read_text())
    assert table.read_text() == classic_control_markdown(merge_results(files))
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _part(method, n_traj, returns, config=None):
    return {"config": config or {"methods": [method]}, "references": {"CartPole-v1": {"obs_dim": 4}},
            "paper_targets": {"CartPole-v1": {"bc": [1]}},
            "runs": [{"env": "CartPole-v1", "method": method, "n_traj": n_traj, "seconds": 1.0}],
            "records": [{"env": "CartPole-v1", "method": method, "n_traj": n_traj, "seed": s, "mean_return": sum(r) / len(r),
                         "returns": r} for s, r in enumerate(returns)]}


def test_merge_results_concatenates_parts(tmp_path):
    path = tmp_path / "a.json"
    path.write_text(json.dumps(_part("bc", 1, [[10.0, 12.0], [20.0, 22.0]])))
    merged = merge_results([path, _part("qvirl", 3, [[500.0, 500.0]])])
    assert [p["file"] for p in merged["parts"]] == [str(path), None]
    assert [p["config"]["methods"] for p in merged["parts"]] == [["bc"], ["qvirl"]]
    assert [(r["method"], r["n_traj"], r["seed"]) for r in merged["records"]] == [("bc", 1, 0), ("bc", 1, 1), ("qvirl", 3, 0)]
    assert [r["method"] for r in merged["runs"]] == ["bc", "qvirl"]
    assert merged["references"] == {"CartPole-v1": {"obs_dim": 4}}
    assert merged["paper_targets"] == {"CartPole-v1": {"bc": [1]}}
    table = classic_control_markdown(merged)
    assert "| CartPole-v1 | BC | 16 [" in table and "(2) | – |" in table
    assert "| CartPole-v1 | QVIRL | – | 500 [500, 500] (1) |" in table


def test_merge_results_rejects_empty_and_foreign_input():
    with pytest.raises(ValueError, match="at least one"):
        merge_results([])
    with pytest.raises(KeyError, match="no 'records'"):
        merge_results([{"config": {}}])
