"""Checkpoint and resume of the one training loop: a run killed (SIGKILL) after a checkpoint, or
during a checkpoint write, and started again with the same checkpoint dir ends bit-identical to an
uninterrupted run, for the strictly-batch (vmapped) loop and the online loop (collection included)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
HELPER = ROOT / "tests" / "resume_runs.py"
ITERATIONS = 60


def _run(kind, ckpt, out, env=None, wait=True):
    cmd = [sys.executable, str(HELPER), kind, str(ckpt), str(ITERATIONS), str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, **(env or {})}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    if wait:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
    return proc


def _checkpoint_iteration(path: Path) -> int:
    return torch.load(path, weights_only=False)["iteration"]


def _kill_when(proc, condition, timeout=300):
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read()[-2000:]}"
        assert time.time() < deadline, "timed out waiting to kill the run"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _same(a_path, b_path):
    a, b = torch.load(a_path, weights_only=False), torch.load(b_path, weights_only=False)
    for pa, pb in zip(a["params"], b["params"], strict=True):
        assert pa.keys() == pb.keys()
        for name in pa:
            assert torch.equal(pa[name], pb[name]), name  # bit-identical, not close
    assert a["stats"]["history"] == b["stats"]["history"]
    if "online_actions" in a["stats"]:
        assert a["stats"]["online_frames"] == b["stats"]["online_frames"]
        assert torch.equal(a["stats"]["online_actions"], b["stats"]["online_actions"])
    return b["stats"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("uninterrupted")
    outs = {}
    for kind in ("batch", "online"):
        outs[kind] = folder / f"{kind}.pt"
        _run(kind, "-", outs[kind])  # no checkpointing at all: saving must not perturb the run either
    return outs


@pytest.mark.slow  # three subprocess runs per loop (~15 s each)
@pytest.mark.parametrize("kind", ["batch", "online"])
def test_sigkill_after_a_checkpoint_then_resume_is_bit_identical(kind, tmp_path, uninterrupted):
    ckpt = tmp_path / "ckpt"
    proc = _run(kind, ckpt, tmp_path / "never.pt", env={"QVIRL_TEST_STEP_SLEEP": "0.03"}, wait=False)
    target = ckpt / "checkpoint.pt"
    _kill_when(proc, lambda: target.exists() and _checkpoint_iteration(target) >= 20)
    killed_at = _checkpoint_iteration(target)
    assert 20 <= killed_at < ITERATIONS
    _run(kind, ckpt, tmp_path / "resumed.pt")
    stats = _same(uninterrupted[kind], tmp_path / "resumed.pt")
    assert stats["resumed_from"] >= killed_at


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["batch", "online"])
def test_sigkill_during_a_checkpoint_write_keeps_the_previous_one(kind, tmp_path, uninterrupted):
    ckpt = tmp_path / "ckpt"
    proc = _run(kind, ckpt, tmp_path / "never.pt", env={"QVIRL_TEST_STALL_SAVE": "3"}, wait=False)
    marker = ckpt / "checkpoint.pt.stalled"
    _kill_when(proc, marker.exists)  # the 3rd write (iteration 30) is half on disk
    assert _checkpoint_iteration(ckpt / "checkpoint.pt") == 20  # the 2nd one is whole
    _run(kind, ckpt, tmp_path / "resumed.pt")
    stats = _same(uninterrupted[kind], tmp_path / "resumed.pt")
    assert stats["resumed_from"] == 20


def test_a_checkpoint_of_another_run_is_refused(tmp_path):
    from torchrl_qvirl.trainers.checkpoint import Checkpointer

    class Box:
        def __init__(self):
            self.value = 0

        def state_dict(self):
            return {"value": self.value}

        def load_state_dict(self, state):
            self.value = state["value"]

    box = Box()
    box.value = 7
    Checkpointer(tmp_path, every=1, tag={"lr": 1e-3}).save(5, {"box": box}, {"history": [], "frames": 0})
    fresh = Box()
    restored = Checkpointer(tmp_path, every=1, tag={"lr": 1e-3}).load({"box": fresh})
    assert restored["iteration"] == 5 and fresh.value == 7
    with pytest.raises(RuntimeError, match="belongs to another run"):
        Checkpointer(tmp_path, every=1, tag={"lr": 1e-2}).load({"box": Box()})
    # an option added later with a null (off) default resumes the older run; set, it is another run
    later = Box()
    assert Checkpointer(tmp_path, every=1, tag={"lr": 1e-3, "new": None}).load({"box": later})["iteration"] == 5
    assert later.value == 7
    with pytest.raises(RuntimeError, match="belongs to another run"):
        Checkpointer(tmp_path, every=1, tag={"lr": 1e-3, "new": 1.0}).load({"box": Box()})
    (tmp_path / "checkpoint.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(RuntimeError, match="unreadable checkpoint"):
        Checkpointer(tmp_path, every=1, tag={"lr": 1e-3}).load({"box": Box()})


@pytest.mark.slow
def test_sigterm_checkpoints_the_current_step_and_exits(tmp_path, uninterrupted):
    ckpt = tmp_path / "ckpt"
    proc = _run("online", ckpt, tmp_path / "never.pt", env={"QVIRL_TEST_STEP_SLEEP": "0.03"}, wait=False)
    target = ckpt / "checkpoint.pt"
    deadline = time.time() + 300
    while not (target.exists() and _checkpoint_iteration(target) >= 10):
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM
    stopped_at = _checkpoint_iteration(target)
    assert 10 <= stopped_at < ITERATIONS  # saved at the step where the signal arrived
    _run("online", ckpt, tmp_path / "resumed.pt")
    assert _same(uninterrupted["online"], tmp_path / "resumed.pt")["resumed_from"] == stopped_at


def test_tabular_fit_resumes_from_its_checkpoint(tmp_path):
    """fit_tabular_qvirl runs in the one loop: a fit stopped at a checkpoint and run again with the same
    checkpoint ends equal to an uninterrupted fit."""
    import torch

    from torchrl_qvirl.envs import gridworld_experiment
    from torchrl_qvirl.trainers import fit_tabular_qvirl
    from torchrl_qvirl.trainers.checkpoint import Checkpointer

    exp = gridworld_experiment("d1")
    mdp = exp.mdp
    args = (mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc, exp.prior_scale)
    full = fit_tabular_qvirl(*args, iterations=120, log_every=20)
    # the first 60 steps with a checkpoint, then the rest from it (the cosine schedule is over 120 steps both times)
    ckpt = Checkpointer(tmp_path, every=30, tag="d1")
    import torchrl_qvirl.trainers.loop as loop

    original = loop.run_loop

    def stop_at_60(update, sample, iterations, **kwargs):
        calls = {"n": 0}

        def counting(batch):
            calls["n"] += 1
            if calls["n"] > 60:
                raise KeyboardInterrupt
            return update(batch)

        return original(counting, sample, iterations, **kwargs)

    import torchrl_qvirl.trainers.tabular as tabular

    tabular.run_loop = stop_at_60
    try:
        with pytest.raises(KeyboardInterrupt):
            fit_tabular_qvirl(*args, iterations=120, log_every=20, checkpoint=ckpt)
    finally:
        tabular.run_loop = original
    assert torch.load(ckpt.path, weights_only=False)["iteration"] == 60
    resumed = fit_tabular_qvirl(*args, iterations=120, log_every=20, checkpoint=ckpt)
    assert torch.equal(resumed.q_loc, full.q_loc) and torch.equal(resumed.reward_sa_scale, full.reward_sa_scale)
    assert resumed.history == full.history


class _Weights:
    """A stateful part holding one tensor, as a module's state_dict would."""

    def __init__(self, value=None):
        self.value = value

    def state_dict(self):
        return {"w": self.value}

    def load_state_dict(self, state):
        self.value = state["w"]


def test_a_damaged_checkpoint_is_refused_and_one_written_before_digests_resumes(tmp_path):
    from torchrl_qvirl.trainers.checkpoint import Checkpointer

    weights = torch.arange(64, dtype=torch.float32) + 0.5
    Checkpointer(tmp_path, every=1).save(5, {"net": _Weights(weights)}, {"history": [], "frames": 0})
    path = tmp_path / "checkpoint.pt"
    data = bytearray(path.read_bytes())
    at = bytes(data).find(weights.numpy().tobytes())
    assert at > 0
    data[at + 4 * 10 + 3] ^= 0x01  # weight 10's exponent: 10.5 becomes a finite, wrong value
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"checkpoint\.pt: SHA-256 differs from the one recorded in "
                                         r".*checkpoint\.pt\.sha256"):
        Checkpointer(tmp_path, every=1).load({"net": _Weights()})
    # the rule for checkpoints written before digests existed: no checkpoint.pt.sha256, resumed unverified
    (tmp_path / "checkpoint.pt.sha256").unlink()
    net = _Weights()
    assert Checkpointer(tmp_path, every=1).load({"net": net})["iteration"] == 5
    assert net.value[10] != weights[10] and torch.equal(net.value[11:], weights[11:])


def test_a_checkpoint_of_another_config_names_only_the_entries_that_differ(tmp_path):
    from torchrl_qvirl.trainers.checkpoint import Checkpointer

    saved = {"lr": 1e-3, "seed": 0, "net": {"num_cells": [256, 256], "activation": "tanh"}, "notes": "x" * 500}
    now = {"lr": 1e-3, "seed": 1, "net": {"num_cells": [256, 256], "activation": "relu"}, "notes": "x" * 500,
           "kl": "full"}
    Checkpointer(tmp_path, every=1, tag=saved).save(3, {"net": _Weights(torch.zeros(1))}, {"history": [], "frames": 0})
    with pytest.raises(RuntimeError) as err:
        Checkpointer(tmp_path, every=1, tag=now).load({"net": _Weights()})
    message = str(err.value)
    assert "belongs to another run" in message
    assert "net.activation: 'tanh' in the checkpoint, 'relu' now" in message
    assert "seed: 0 in the checkpoint, 1 now" in message and "kl: absent in the checkpoint, 'full' now" in message
    assert "lr" not in message and "num_cells" not in message and "xxxx" not in message


def test_a_resume_says_the_step_it_resumes_from(tmp_path, capsys):
    from torchrl_qvirl.trainers.checkpoint import Checkpointer

    Checkpointer(tmp_path, every=1).save(7, {"net": _Weights(torch.zeros(1))}, {"history": [], "frames": 0})
    capsys.readouterr()
    Checkpointer(tmp_path, every=1).load({"net": _Weights()})
    assert f"resumed from step 7 ({tmp_path / 'checkpoint.pt'})" in capsys.readouterr().err
