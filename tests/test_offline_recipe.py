"""End-to-end: the classic-control recipe (a tiny sweep in a subprocess, checking the JSON schema
and the plot) and QVIRL imitating the CartPole expert from a single demonstration."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_qvirl.data import load_demonstrations, sample_trajectories, trajectory_ids
from torchrl_qvirl.experts.classic import evaluate_policy
from torchrl_qvirl.envs.classic_control import make_classic_env
from torchrl_qvirl.modules.actor import QVIRLActor
from torchrl_qvirl.objectives import QVIRLLoss
from torchrl_qvirl.trainers.offline import METHODS, OfflineConfig, apprentice_actor, train_offline

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))  # the recipe's utils
VENV_PYTHON = ROOT / ".venv" / "bin" / "python"
EVAL_SEED = 1_000_000  # disjoint from the demonstration seeds, as in the recipe


def test_classic_control_recipe_tiny_sweep(tmp_path):
    results, plot = tmp_path / "cc.json", tmp_path / "cc.png"
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    cmd = [
        python, "recipes/classic_control.py",
        "envs=[CartPole-v1]", "methods=[qvirl,avril,bc]", "num_trajectories=[1]", "seeds=2",
        "train.iterations=100", "eval_episodes=3", "progress=false",
        f"results_path={results}", f"plot_path={plot}", f"models_dir={tmp_path / 'models'}",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"wrote {results}" in proc.stdout
    for method in METHODS:
        assert f"CartPole-v1 {method} n_traj=1: mean return" in proc.stdout

    out = json.loads(results.read_text())
    assert set(out) == {"command", "provenance", "config", "references", "paper_targets", "runs", "records"}
    assert out["command"].startswith("python ") and "train.iterations=100" in out["command"]
    assert {"commit", "date", "cpu"} <= set(out["provenance"])
    assert out["config"]["train"]["iterations"] == 100 and out["config"]["seeds"] == 2

    records = out["records"]
    assert len(records) == 3 * 2
    assert {(r["method"], r["seed"]) for r in records} == {(m, s) for m in METHODS for s in range(2)}
    for r in records:
        assert {"env", "method", "n_traj", "seed", "mean_return", "returns", "train_seconds"} <= set(r)
        assert r["env"] == "CartPole-v1" and r["n_traj"] == 1
        assert isinstance(r["mean_return"], float) and math.isfinite(r["mean_return"])
        assert len(r["returns"]) == 3 and all(1.0 <= x <= 500.0 for x in r["returns"])
        assert r["mean_return"] == pytest.approx(sum(r["returns"]) / 3)
        assert isinstance(r["train_seconds"], float) and r["train_seconds"] > 0

    # final models: the QVIRL posteriors reload with equal outputs' shapes, the baselines' weights are there
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs import make_classic_env

    for seed in range(2):
        loaded = load_model(tmp_path / "models" / "CartPole-v1" / "qvirl-1traj" / f"seed{seed}", env=make_classic_env("CartPole-v1"))
        assert loaded.saved_metadata == {"env": "CartPole-v1", "n_traj": 1, "seed": seed}
        for method in ("avril", "bc"):
            assert (tmp_path / "models" / "CartPole-v1" / f"{method}-1traj" / f"seed{seed}.pt").stat().st_size > 0

    runs = out["runs"]
    assert [(r["env"], r["method"], r["n_traj"]) for r in runs] == [("CartPole-v1", m, 1) for m in METHODS]
    for r in runs:
        assert r["seconds"] > 0
        assert r["iterations_per_second"] == pytest.approx(100 / r["seconds"])

    ref = out["references"]["CartPole-v1"]
    assert ref["obs_dim"] == 4 and ref["num_actions"] == 2 and ref["max_episode_steps"] == 500
    assert ref["prior_loc"] == 0.0 and ref["prior_scale"] == 1.0 and ref["target_return"] == 500.0
    assert {"expert_return", "random_return"} <= set(ref)
    targets = out["paper_targets"]
    assert set(targets) >= {"CartPole-v1", "Acrobot-v1", "LunarLander-v2"}
    assert targets["CartPole-v1"]["bc"] == [175, 311, 412, 466, 499]

    data = plot.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_classic_control_recipe_reports_bc_at_its_held_out_length(tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    cmd = [python, "recipes/classic_control.py", "envs=[CartPole-v1]", "methods=[bc]", "num_trajectories=[1]", "seeds=2",
           "train.iterations=100", "eval_episodes=2", "progress=false", "held_out.trajectories=3", "held_out.every=25",
           f"results_path={tmp_path / 'cc.json'}", f"plot_path={tmp_path / 'cc.png'}", f"models_dir={tmp_path / 'models'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads((tmp_path / "cc.json").read_text())
    (run,) = out["runs"]
    curve = run["held_out"]["curve"]
    assert [step for step, _ in curve] == [25, 50, 75, 100]
    by_label = {}
    for r in out["records"]:
        by_label.setdefault(r["method"], {})[r["seed"]] = r
    assert set(by_label) == {"bc", "bc-held-out"}
    for seed in range(2):
        scores = [row[seed] for _, row in curve]
        best = curve[scores.index(max(scores))][0]
        assert run["held_out"]["best_step"][seed] == best == by_label["bc-held-out"][seed]["iterations"]
        assert by_label["bc"][seed]["iterations"] == 100
        assert (tmp_path / "models" / "CartPole-v1" / "bc-held-out-1traj" / f"seed{seed}.pt").exists()
    # the held-out trajectories lie outside each draw
    from classic_control_utils import held_out_draw

    pool = load_demonstrations(ROOT / "demos" / "CartPole-v1")
    draw = sample_trajectories(pool, 1, seed=0)
    held = held_out_draw(pool, draw, 3, seed=10_000)
    assert not set(trajectory_ids(held).tolist()) & set(trajectory_ids(draw).tolist())
    assert len(trajectory_ids(held)) == 3
    with pytest.raises(ValueError, match="outside a draw of 1"):
        held_out_draw(pool, draw, 10_000, seed=0)


def test_qvirl_imitates_cartpole_expert_from_one_trajectory():
    """QVIRL from a single 500-step expert trajectory (paper Sec. 4.1: ≈ expert level).

    Measured here (demo draw seed 0, train seed 0, 1500 iterations, 5 evaluation episodes from
    seed 1e6): mean return 500 (all five episodes 500; with the per-replay sampling before
    MemberReplay: 486)."""
    env = make_classic_env("CartPole-v1")
    pool = load_demonstrations(ROOT / "demos" / "CartPole-v1", observation_spec=env.observation_spec["observation"],
                               action_spec=env.action_spec)
    demo = sample_trajectories(pool, 1, seed=0)
    assert trajectory_ids(demo).numel() == 1 and demo.batch_size == (500,)
    cfg = OfflineConfig(iterations=1500)
    members, stats = train_offline("qvirl", [demo], 4, 2, cfg, seed=0, progress=False, log_every=500)
    assert len(members) == 1 and isinstance(members[0], QVIRLLoss)
    assert members[0].num_expert == 500
    assert [h["iteration"] for h in stats["history"]] == [0, 500, 1000, 1499]
    assert stats["iterations_per_second"] == pytest.approx(1500 / stats["seconds"])
    first, last = stats["history"][0], stats["history"][-1]
    assert last["loss_likelihood"] < first["loss_likelihood"]

    actor = apprentice_actor("qvirl", members[0], spec=env.action_spec)
    assert isinstance(actor, QVIRLActor)
    ev = evaluate_policy("CartPole-v1", actor, 5, seed=EVAL_SEED)
    env.close()
    print(f"QVIRL CartPole 1 trajectory: mean return {ev['mean_reward']:.1f} {ev['episode_reward']}")
    assert ev["num_episodes"] == 5
    assert ev["mean_reward"] >= 400.0, ev["episode_reward"]


def test_classic_control_markdown_table():
    """The report table: one cell per (env, method, n_traj) with the grand mean over models, its
    interval and the number of models; targets and the expert/random returns beside."""
    from torchrl_qvirl.paper import classic_control_markdown

    records = [
        {"env": "CartPole-v1", "method": m, "n_traj": n, "seed": s, "returns": [base + s, base + s + 2.0]}
        for m, base in (("qvirl", 400.0), ("bc", 100.0)) for n in (1, 3) for s in range(3)
    ]
    table = classic_control_markdown({"records": records,
                                      "references": {"CartPole-v1": {"expert_return": 500.0, "random_return": 21.7}}})
    lines = table.splitlines()
    assert lines[0] == "| env | method | 1 traj | 3 traj |"
    qvirl = next(line for line in lines if "| QVIRL |" in line)
    assert qvirl.count("402 [") == 2 and qvirl.count("(3)") == 2  # mean of 400..404 over 3 models
    assert "102 [" in next(line for line in lines if "| BC |" in line)
    assert "| CartPole-v1 | expert / random return | 500.0 / 21.7 |" in lines
    assert "| CartPole-v1 | target: bc | 175 | 311 |" in lines  # the paper's values under the columns shown


@pytest.mark.parametrize("method", ["qvirl", "bc"])
def test_one_member_trains_as_member_zero_of_an_ensemble(method):
    """K = 1 runs the plain loss (no vmap); member 0 of K = 2 draws the same initialisation and the same
    rows (MemberReplay's [K, 2B] draw starts with member 0's), so both paths train the same network."""
    pool = load_demonstrations(ROOT / "demos" / "CartPole-v1")
    demos = [sample_trajectories(pool, 1, seed=s) for s in range(2)]
    cfg = OfflineConfig(iterations=60, num_cells=(16,))
    alone, _ = train_offline(method, demos[:1], 4, 2, cfg, seed=3, progress=False)
    together, _ = train_offline(method, demos, 4, 2, cfg, seed=3, progress=False)
    a, b = alone[0].state_dict(), together[0].state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    other = together[1].state_dict()
    assert any(not torch.allclose(a[k].float(), other[k].float()) for k in a if a[k].is_floating_point())


@pytest.mark.parametrize("method, members", [("qvirl", 2), ("avril", 1)])
def test_a_diverging_run_says_it_diverged(tmp_path, method, members):
    """lr = 1e8 (``recipes/classic_control.py train.lr=1e8``) blows the networks up within a few steps.
    Vmapped members (the functional checks skipped) give a non-finite loss term; one eager AVRIL member
    had its overflowing scale refused deep inside the KL ("scale must be a non-negative standard
    deviation"). Both now raise TrainingDivergedError: the iteration, the term, lr / 10 to try; and the
    checkpoint holds the last finite step, not the non-finite parameters."""
    from torchrl_qvirl.trainers.checkpoint import Checkpointer
    from torchrl_qvirl.trainers.loop import TrainingDivergedError

    pool = load_demonstrations(ROOT / "demos" / "CartPole-v1")
    demos = [sample_trajectories(pool, 1, seed=s) for s in range(members)]
    cfg = OfflineConfig(iterations=40, lr=1e8)  # the recipe's networks (2x64)
    checkpoint = Checkpointer(tmp_path / "ckpt", every=1)
    with pytest.raises(TrainingDivergedError, match="^training diverged at iteration [0-9]+ of 40: ") as info:
        train_offline(method, demos, 4, 2, cfg, seed=0, progress=False, checkpoint=checkpoint)
    err = info.value
    message = str(err)
    assert message.endswith("; try a smaller learning rate, e.g. lr=1e+07 (the configured lr 1e+08 / 10)"), message
    assert 0 < err.iteration < 40 and err.lrs == [1e8]
    assert err.term is not None and err.term.startswith("loss_") and err.term in message
    if members > 1:
        assert f"the loss term {err.term} is " in message and "for members" in message
    else:
        assert "NonFiniteValueError" in message or "are non-finite" in message
    saved = torch.load(checkpoint.path, weights_only=False)
    assert saved["iteration"] <= err.iteration
    flat = [v for v in saved["stateful"]["loss"].values() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    assert flat and all(torch.isfinite(v).all() for v in flat)
