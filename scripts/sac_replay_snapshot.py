"""Rebuild a medium snapshot's replay (D4RL's medium-replay) from a SAC expert's training checkpoint.

    python scripts/sac_replay_snapshot.py --checkpoint-dir ckpt/walker --task Walker2d-v4 --frames 270000 \
        --snapshot datasets/Walker2d-v4-medium-snapshot

``recipes/train_expert.py`` writes ``<snapshot>/replay`` when the medium policy is taken. Before
``transitions_to_pool`` split a resumed collector's reused trajectory ids, a snapshot taken after a resume kept
only the trajectories whose ids no other process of the run had used (Walker2d-v4: 54,388 of 270,000 transitions). The
checkpoint's replay buffer (1M rows, never overwritten before 1M frames) still holds the same rows in the same
order, so its first ``--frames`` rows are the buffer the snapshot saw: this writes their complete trajectories
as ``<snapshot>/replay`` and records the count and this command in ``<snapshot>/snapshot.json``.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_qvirl.data import save_demonstrations, transitions_to_pool
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.trainers.checkpoint import CHECKPOINT_FILE, CHECKPOINT_FORMAT


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint-dir", required=True, help="the expert run's checkpoint.dir")
    parser.add_argument("--task", required=True)
    parser.add_argument("--frames", type=int, required=True, help="the snapshot's frames (its snapshot.json)")
    parser.add_argument("--snapshot", required=True, help="the snapshot folder (policy.pt, snapshot.json)")
    args = parser.parse_args()
    check_mujoco_env_name(args.task)
    snapshot = Path(args.snapshot)
    note = json.loads((snapshot / "snapshot.json").read_text())
    if note.get("env_name") != args.task or int(note.get("frames", -1)) != args.frames:
        raise SystemExit(f"{snapshot}/snapshot.json is of {note.get('env_name')} at {note.get('frames')} frames, "
                         f"not {args.task} at {args.frames}")
    path = Path(args.checkpoint_dir) / CHECKPOINT_FILE
    state = torch.load(path, weights_only=False, map_location="cpu")
    sac = state.get("tag", {}).get("sac") if isinstance(state, dict) and state.get("format") == CHECKPOINT_FORMAT else None
    if not isinstance(sac, dict) or "replay" not in state["stateful"]:
        raise SystemExit(f"{path}: not a checkpoint of recipes/train_expert.py's SAC (with its replay buffer)")
    size = int(sac["buffer_size"])  # the run's own buffer (torchrl_qvirl.trainers.sac)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=1)
    buffer.load_state_dict(state["stateful"]["replay"])
    del state
    if len(buffer) < args.frames:
        raise SystemExit(f"{path} holds {len(buffer)} transitions, fewer than the snapshot's {args.frames}")
    if len(buffer) >= size:
        raise SystemExit(f"{path}'s buffer is full ({size} rows): its first rows may no longer be the snapshot's")
    pool = transitions_to_pool(buffer[: args.frames])
    env = make_mujoco_env(args.task)
    save_demonstrations(pool, snapshot / "replay", observation_spec=env.observation_spec["observation"],
                        action_spec=env.action_spec)
    note.setdefault("replay_transitions_before", note.get("replay_transitions"))  # the snapshot's own count, kept on a re-run
    note.update(replay_transitions=int(pool.batch_size[0]), replay_trajectories=int(pool["traj_id"].max()) + 1,
                replay_rebuilt_by=shlex.join(["python", *sys.argv]))
    atomic_write_json(snapshot / "snapshot.json", note)
    print(json.dumps(note))


if __name__ == "__main__":
    main()
