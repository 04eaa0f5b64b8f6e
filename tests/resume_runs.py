"""Child process of tests/test_resume.py: one small training run of the strictly-batch (vmapped) or
the online loop, with a checkpoint dir, writing its final parameters and history.

    python tests/resume_runs.py <batch|online> <checkpoint_dir|-> <iterations> <out.pt>

Environment: ``QVIRL_TEST_STEP_SLEEP`` (seconds per step, so the parent can kill mid-run),
``QVIRL_TEST_STALL_SAVE=k`` (the k-th checkpoint write stops half-way and hangs: a kill then hits
the write itself).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _patch_for_faults():
    sleep = float(os.environ.get("QVIRL_TEST_STEP_SLEEP", "0"))
    stall = int(os.environ.get("QVIRL_TEST_STALL_SAVE", "0"))
    import torchrl_qvirl.trainers.checkpoint as ckpt
    from torchrl_qvirl.record import atomic

    if stall:
        calls = {"n": 0}
        original = ckpt.atomic_torch_save

        def stalled(obj, path, **kwargs):
            calls["n"] += 1
            if calls["n"] < stall:
                return original(obj, path, **kwargs)

            def half(f):
                f.write(b"PK\x03\x04" + b"\0" * 4096)  # the start of a torch zip, then the process hangs
                f.flush()
                Path(str(path) + ".stalled").write_text("1")
                time.sleep(600)

            return atomic.atomic_write(path, half)

        ckpt.atomic_torch_save = stalled
    return sleep


def main(kind: str, checkpoint_dir: str, iterations: int, out: str) -> None:
    sleep = _patch_for_faults()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    from torchrl_qvirl import QVIRLActor, QVIRLEncoder, QVIRLLoss
    from torchrl_qvirl.data import QVIRLReplay, load_demonstrations, sample_trajectories
    from torchrl_qvirl.envs.classic_control import make_classic_env
    from torchrl_qvirl.trainers.checkpoint import Checkpointer
    from torchrl_qvirl.trainers.offline import OfflineConfig, train_offline
    from torchrl_qvirl.trainers.online import OnlineConfig, train_online

    checkpoint = None if checkpoint_dir == "-" else Checkpointer(checkpoint_dir, every=10, tag=kind)
    pool = load_demonstrations(ROOT / "demos" / "CartPole-v1")
    if kind == "batch":
        import torchrl_qvirl.trainers.offline as offline

        demos = [sample_trajectories(pool, 1, seed=s) for s in range(3)]
        if sleep:
            run_loop = offline.run_loop

            def slow(update, sample, *a, **k):
                return run_loop(update, lambda: (time.sleep(sleep), sample())[1], *a, **k)

            offline.run_loop = slow
        cfg = OfflineConfig(iterations=iterations, num_cells=(16,))
        members, stats = train_offline("qvirl", demos, 4, 2, cfg, seed=1, progress=False, log_every=5,
                                       checkpoint=checkpoint)
        params = [dict(m.state_dict()) for m in members]
    else:
        demos = sample_trajectories(pool, 1, seed=0)
        encoder = QVIRLEncoder.mlp(4, 2, num_cells=(16,))
        loss = QVIRLLoss(encoder, num_expert=demos.batch_size[0])
        replay = QVIRLReplay(demos, online_capacity=1000, batch_size=16, kl_batch_size=16, seed=3)
        actor = QVIRLActor(encoder, spec=make_classic_env("CartPole-v1").action_spec)  # Thompson draws when collecting
        if sleep:
            sample = replay.sample
            replay.sample = lambda: (time.sleep(sleep), sample())[1]
        cfg = OnlineConfig(iterations=iterations, collect_every=7, frames_per_collect=24, action_noise=0.0,
                           log_every=5, seed=11)
        stats = train_online(loss, replay, lambda: make_classic_env("CartPole-v1"), actor, cfg, progress=False,
                             checkpoint=checkpoint)
        params = [dict(loss.state_dict())]
        stats["online_actions"] = replay.sources["online"][: stats["online_frames"]].get("action").clone()
    stats.pop("seconds", None)
    stats.pop("iterations_per_second", None)
    torch.save({"params": params, "stats": stats}, out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4])
