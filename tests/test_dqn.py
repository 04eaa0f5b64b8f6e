"""The DQN trainer (experts, reward transfer) runs in the library's one loop: checkpoint and resume."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.dqn import DQNConfig, train_dqn

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(total_frames=1024, frames_per_batch=128, num_envs=4, init_random_frames=256, eval_interval_frames=256,
             batch_size=32, num_cells=(16,))


def _score(actor) -> float:
    return float(sum(p.detach().abs().sum() for p in actor.parameters()))  # deterministic in the weights


def test_schedule_scores_and_stop():
    cfg = DQNConfig(**SMALL)
    actor, run = train_dqn("CartPole-v1", cfg, _score, seed=0, progress=False)
    assert run["frames"] == 1024 and [h["frames"] for h in run["history"]] == [256, 512, 768, 1024]
    assert run["updates"] == (1024 // 128 - 2 + 1) * 64  # updates from the last warm-up batch on
    best = max(run["history"], key=lambda h: h["score"])
    assert run["selected_at_frames"] == best["frames"] and _score(actor) == pytest.approx(best["score"])
    # stop_score: the run ends at the first evaluation that reaches it
    first = run["history"][0]["score"]
    _, stopped = train_dqn("CartPole-v1", DQNConfig(**SMALL, stop_score=first - 1e-6), _score, seed=0, progress=False)
    assert stopped["stopped_early"] and stopped["frames"] == 256 and len(stopped["history"]) == 1


def test_a_finished_checkpoint_restores_without_training(tmp_path):
    cfg = DQNConfig(**SMALL)
    ckpt = Checkpointer(tmp_path, every=50, tag="dqn")
    actor, run = train_dqn("CartPole-v1", cfg, _score, seed=0, progress=False, checkpoint=ckpt)
    again, rerun = train_dqn("CartPole-v1", cfg, _score, seed=0, progress=False, checkpoint=ckpt)
    assert rerun["resumed_from"] == run["updates"] and rerun["history"] == run["history"]
    for a, b in zip(actor.parameters(), again.parameters()):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_train_expert_killed_then_resumed(tmp_path):
    """recipes/train_expert.py checkpoint.dir=DIR: SIGKILL after a checkpoint, the same command resumes and
    finishes the full schedule (the learner continues exactly; the env restarts from fresh episodes)."""
    ckpt = tmp_path / "ckpt"
    cmd = [sys.executable, "recipes/train_expert.py", "env.name=CartPole-v1", "collector.total_frames=8192",
           "eval.interval_frames=2048", "eval.episodes=2", "eval.final_episodes=3", "eval.stop_return=100000",
           f"checkpoint.dir={ckpt}", "checkpoint.every=200", f"output.checkpoint={tmp_path / 'e.pt'}",
           f"output.results={tmp_path / 'r.json'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    target = ckpt / "checkpoint.pt"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if target.exists() and torch.load(target, weights_only=False)["iteration"] >= 600:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.5)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    killed_at = torch.load(target, weights_only=False)["iteration"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["resumed_from"] >= killed_at >= 600
    assert out["training_frames"] == 8192 and out["gradient_updates"] == (8192 // 256 - 4 + 1) * 128
    assert [h["frames"] for h in out["eval_history"]] == [2048, 4096, 6144, 8192]
    # the stopping point is not part of the run: the finished run trains on to more frames
    longer = [a if not a.startswith("collector.total_frames=") else "collector.total_frames=10240" for a in cmd]
    done = subprocess.run(longer, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    more = json.loads((tmp_path / "r.json").read_text())
    assert more["resumed_from"] == out["gradient_updates"] and more["training_frames"] == 10240
    assert [h["frames"] for h in more["eval_history"]] == [2048, 4096, 6144, 8192, 10240]
    # any other change of config is refused, by name
    other = subprocess.run(longer + ["optim.lr=1e-2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert other.returncode != 0 and "belongs to another run" in other.stderr


def test_train_expert_writes_the_best_policy_so_far_before_it_ends(tmp_path):
    """output.save_best: a run killed mid-training (here at its first written best, long before the end) has left
    its best policy so far and a results file marked provisional, with the curve up to then."""
    from torchrl_qvirl.experts.classic import load_expert

    cmd = [sys.executable, "recipes/train_expert.py", "env.name=CartPole-v1", "collector.total_frames=1000000",
           "eval.interval_frames=1024", "eval.episodes=2", "eval.stop_return=100000",
           f"output.checkpoint={tmp_path / 'e.pt'}", f"output.results={tmp_path / 'r.json'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (tmp_path / "r.png").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    out = json.loads((tmp_path / "r.json").read_text())
    best = max(out["eval_history"], key=lambda h: h["mean"])  # the first evaluation, unless a later best came in between
    assert out["provisional"] and out["eval_history"][0]["frames"] == 1024
    assert out["selected_at_frames"] == best["frames"] and out["periodic_score"] == best["mean"]
    actor, meta = load_expert(tmp_path / "e.pt", return_metadata=True)
    assert meta["provisional"] and meta["selected_at_frames"] == best["frames"] and meta["env_name"] == "CartPole-v1"
