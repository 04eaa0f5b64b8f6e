"""Training iterations per second of QVIRL, AVRIL and BC on the classic-control configuration
(2x64 ELU, batch 64, Adam with weight decay; CartPole-v1 demonstrations), single-threaded and with
all cores, plus K seeds at once with torch.vmap, and the wall time of a 200k-iteration QVIRL run.

    python benchmarks/train_speed.py                    # measured it/s; 200k wall time extrapolated
    python benchmarks/train_speed.py --full-run         # also time a real 200k-iteration QVIRL run
    python benchmarks/train_speed.py --full-run-only    # only the real 200k-iteration run (1 thread)
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch

from torchrl_qvirl.data import load_demonstrations, sample_trajectories
from torchrl_qvirl.envs.classic_control import check_classic_env_name
from torchrl_qvirl.trainers.offline import METHODS, OfflineConfig, train_offline


def speed(method, demos, info, iterations, threads):
    torch.set_num_threads(threads)
    cfg = OfflineConfig(iterations=iterations)
    _, stats = train_offline(method, demos, info.obs_dim, info.num_actions, cfg, progress=False)
    return stats["iterations_per_second"]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--vmap-members", type=int, default=10)
    parser.add_argument("--full-run", action="store_true")
    parser.add_argument("--full-run-only", action="store_true", help="skip the it/s measurements")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    info = check_classic_env_name(args.env)
    pool = load_demonstrations(f"demos/{args.env}")
    demos = sample_trajectories(pool, 1, seed=0)
    cores = os.cpu_count()
    out = {"env": args.env, "iterations": args.iterations, "cores": cores, "torch": torch.__version__, "it_per_s": {}}
    for threads in [] if args.full_run_only else sorted({1, cores}):
        for method in METHODS:
            its = speed(method, [demos], info, args.iterations, threads)
            out["it_per_s"][f"{method}/threads={threads}"] = round(its, 1)
            print(f"{method:6s} threads={threads}: {its:7.1f} it/s (one model)")
    torch.set_num_threads(1)
    if not args.full_run_only:
        k = args.vmap_members
        its = speed("qvirl", [sample_trajectories(pool, 1, seed=s) for s in range(k)], info, args.iterations, 1)
        out["it_per_s"][f"qvirl/vmap{k}/threads=1"] = round(its, 1)
        print(f"qvirl  vmap x{k} threads=1: {its:7.1f} it/s = {its * k:7.1f} model-it/s")
        best = max(v for key, v in out["it_per_s"].items() if key.startswith("qvirl/threads"))
        out["qvirl_200k_seconds_extrapolated"] = round(200_000 / best, 1)
        print(f"200k-iteration QVIRL run, extrapolated from the best single-model rate: {200_000 / best / 60:.1f} min")
    if args.full_run or args.full_run_only:
        torch.set_num_threads(1)
        start = time.perf_counter()
        train_offline("qvirl", [demos], info.obs_dim, info.num_actions, OfflineConfig(iterations=200_000), progress=True)
        out["qvirl_200k_seconds_measured"] = round(time.perf_counter() - start, 1)
        print(f"200k-iteration QVIRL run, measured: {out['qvirl_200k_seconds_measured'] / 60:.1f} min")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
