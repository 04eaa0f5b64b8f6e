"""Training iterations per second of every loss, eager / compiled / bf16, one model or K vmapped.

Classic control (``qvirl``, ``avril``, ``bc``): the paper's configuration (2x64 ELU, batch 64, Adam
with weight decay) on one CartPole-v1 demonstration. Safety Gymnasium (``qvirl_safety``): the default
main job's step (``recipes/config/safety_online.yaml``: 2x128 ReLU, 100 contrast actions, full KL,
batch 64 + KL batch 64 half online) on SafetyPointGoal1-v0 demonstrations, the online storage filled
with perturbed demonstrations; ``qvirl_safety_policy`` adds the two apprentice-policy losses and
the policy-proposed next action (``actor.kind=policy``); ``qvirl_safety_simulated`` the KL at 8 simulated
contrast actions per online row (``loss.kl_contrast_next=simulated``). Offline RL on relabelled MuJoCo data
(``iql``): TorchRL's IQLLoss step of ``recipes/mujoco_iql.py`` (2x256 ReLU, batch 256, HalfCheetah-v4's sizes:
observation 17, action 6; loss, backward, Adam, Polyak). One iteration of a ``vmap<K>`` entry trains
all K members. Timed after warm-up (compilation excluded and reported apart), CPU time of this process.

    python benchmarks/train_speed.py --json results/train_speed.json          # the whole table
    python benchmarks/train_speed.py --losses qvirl --ks 1 --threads 1         # one entry
    python benchmarks/train_speed.py --full-run-only                          # a real 200k-iteration QVIRL run

Keys: ``it_per_s["<loss>[/compiled][/bf16][/vmap<K>]/threads=<n>"]``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402
from torchrl_qvirl.data import MemberReplay, load_demonstrations, sample_trajectories  # noqa: E402
from torchrl_qvirl.envs.classic_control import check_classic_env_name  # noqa: E402
from torchrl_qvirl.objectives.avril import add_next_action  # noqa: E402
from torchrl_qvirl.trainers.ensemble import VmappedLoss  # noqa: E402
from torchrl_qvirl.trainers.offline import OfflineConfig, make_offline_loss, train_offline  # noqa: E402
from torchrl_qvirl.trainers.update import make_update  # noqa: E402

CLASSIC = ("qvirl", "avril", "bc")
SAFETY = ("qvirl_safety", "qvirl_safety_policy", "qvirl_safety_simulated")
OFFLINE_RL = ("iql",)


def classic_setup(method: str, k: int, env: str = "CartPole-v1"):
    """(module, optimizer params, sample) of K classic-control members (K = 1: no vmap)."""
    info = check_classic_env_name(env)
    pool = load_demonstrations(ROOT / "demos" / env)
    demos = [sample_trajectories(pool, 1, seed=s) for s in range(k)]
    if method == "avril":
        demos = [add_next_action(d.clone()) for d in demos]
    cfg = OfflineConfig()
    losses = [make_offline_loss(method, info.obs_dim, info.num_actions, cfg, d.batch_size[0]) for d in demos]
    replay = MemberReplay(demos, batch_size=cfg.batch_size, seed=0)  # as train_offline
    key = None if method == "qvirl" else "expert"
    if k == 1:
        module, params = losses[0], list(losses[0].parameters())
    else:
        module = VmappedLoss(losses)
        params = list(module.params.values(True, True))

    def sample():
        batch = replay.sample() if k > 1 else replay.sample()[0]
        return batch if key is None else batch.get(key)
    return module, params, {}, sample


def safety_setup(method: str, k: int, bf16: bool):
    """(module, optimizer params, extra losses, sample) of the Safety step (K = 1: no vmap)."""
    from safety_utils import make_qvirl

    from torchrl_qvirl.envs.safety import make_safety_env

    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml")
    cfg.model.matmul_dtype = "bfloat16" if bf16 else "float32"
    cfg.actor.kind = "policy" if method == "qvirl_safety_policy" else "candidates"  # qvirl_safety: the posterior's step alone
    branches = 8 if method == "qvirl_safety_simulated" else 0  # the online rows carry 8 simulator branches each
    if branches:
        cfg.loss.kl_contrast_actions, cfg.loss.kl_contrast_next = branches, "simulated"
    demos = load_demonstrations(ROOT / "demos" / cfg.env.name)
    spec = make_safety_env(cfg.env.name).action_spec
    members = []
    for j in range(k):
        cfg.seed = j
        loss, replay, _, policy_losses = make_qvirl(cfg, spec, demos)
        online = demos[: min(5000, demos.batch_size[0])].clone()
        online["action"] = (online["action"] + 0.3 * torch.randn_like(online["action"])).clamp(-1, 1)
        if branches:  # stand-ins for the recorded branches (their values do not change the step's cost)
            n = online.batch_size[0]
            online["contrast_action"] = torch.rand(n, branches, spec.shape[-1]) * 2 - 1
            online["contrast_next_observation"] = online["next", "observation"].unsqueeze(1) + 0.01 * torch.randn(
                n, branches, online["observation"].shape[-1])
        replay.extend_online(online.exclude("traj_id", "step"))
        members.append((loss, replay, policy_losses))
    if k == 1:
        loss, replay, policy_losses = members[0]
        params = list(loss.parameters()) + [p for m in policy_losses.values() for p in m.parameters()]
        return loss, params, policy_losses, replay.sample
    if method != "qvirl_safety":
        raise ValueError("vmapped Safety members: qvirl_safety only (the apprentice policies are separate modules)")
    module = VmappedLoss([m[0] for m in members])
    return module, list(module.params.values(True, True)), {}, lambda: torch.stack([m[1].sample() for m in members])


def iql_setup(k: int, compiled: bool):
    """(update, sample) of K IQL members on a HalfCheetah-sized dataset (100k random transitions; the step's
    cost does not depend on the values), exactly the update of :func:`~torchrl_qvirl.trainers.iql.train_iql`."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from torchrl_qvirl.data import RelabelledReplay
    from torchrl_qvirl.trainers.iql import IQLConfig, make_iql_members, make_iql_update

    n, obs, act = 100_000, 17, 6
    done = torch.rand(n, 1) < 0.001
    data = TensorDict(observation=torch.randn(n, obs), action=torch.rand(n, act) * 2 - 1,
                      next=TensorDict(observation=torch.randn(n, obs), done=done, terminated=done.clone(), batch_size=[n]),
                      batch_size=[n])
    cfg = IQLConfig(compile=compiled)
    replay = RelabelledReplay(data, torch.randn(k, n), batch_size=cfg.batch_size, seeds=list(range(k)), squeeze=k == 1)
    module = make_iql_members(obs, Bounded(-torch.ones(act), torch.ones(act), shape=(act,)), cfg, list(range(k)))
    update, _, _ = make_iql_update(module, cfg)
    return update, replay.sample


def measure(loss: str, k: int, threads: int, compiled: bool, bf16: bool, iterations: int, warmup: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if loss in OFFLINE_RL:
        update, sample = iql_setup(k, compiled)
        return _time(update, sample, iterations, warmup)
    if loss in CLASSIC:
        module, params, extra, sample = classic_setup(loss, k)
    else:
        module, params, extra, sample = safety_setup(loss, k, bf16)
    optimizer = torch.optim.Adam(params, lr=1e-3, weight_decay=1e-3)
    update = make_update(module, optimizer, extra_losses=extra, compile=compiled)
    return _time(update, sample, iterations, warmup)


def _time(update, sample, iterations: int, warmup: int) -> dict:
    start = time.perf_counter()
    for _ in range(warmup):
        update(sample())
    warm = time.perf_counter() - start
    cpu, wall = time.process_time(), time.perf_counter()
    for _ in range(iterations):
        update(sample())
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    # it/s from wall time; CPU time per thread reported beside it (the machine may be shared)
    return {"it_per_s": iterations / wall, "cpu_ms_per_it": 1000 * cpu / iterations, "warmup_s": warm}


def key(loss, k, threads, compiled, bf16):
    return loss + ("/compiled" if compiled else "") + ("/bf16" if bf16 else "") + (f"/vmap{k}" if k > 1 else "") + f"/threads={threads}"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--losses", nargs="+", default=list(CLASSIC + SAFETY + OFFLINE_RL))
    parser.add_argument("--ks", nargs="+", type=int, default=[1, 3, 10])
    parser.add_argument("--threads", nargs="+", type=int, default=sorted({1, os.cpu_count() or 1}))
    parser.add_argument("--compiled", nargs="+", default=["eager", "compiled"], choices=["eager", "compiled"])
    parser.add_argument("--iterations", type=int, default=300, help="timed iterations (classic); Safety runs a tenth")
    parser.add_argument("--compiled-ks", nargs="+", type=int, default=[1, 10],
                        help="K values also timed compiled (each compile costs ~45-150 s)")
    parser.add_argument("--full-run-only", action="store_true", help="only a real 200k-iteration QVIRL run (1 thread)")
    parser.add_argument("--json", default=None, help="merge the figures into this JSON file")
    args = parser.parse_args()
    out = {"cores": os.cpu_count(), "torch": torch.__version__, "it_per_s": {}, "cpu_ms_per_it": {}, "warmup_s": {}}
    if args.full_run_only:
        torch.set_num_threads(1)
        info = check_classic_env_name("CartPole-v1")
        demos = sample_trajectories(load_demonstrations(ROOT / "demos" / "CartPole-v1"), 1, seed=0)
        for compiled in (False, True):
            start = time.perf_counter()
            train_offline("qvirl", [demos], info.obs_dim, info.num_actions,
                          OfflineConfig(iterations=200_000, compile=compiled), progress=True)
            name = "qvirl_200k_seconds_measured" + ("_compiled" if compiled else "")
            out[name] = round(time.perf_counter() - start, 1)
            print(f"{name}: {out[name] / 60:.1f} min")
    else:
        for loss in args.losses:
            for bf16 in ([False, True] if loss in SAFETY else [False]):
                for k in args.ks:
                    if loss in ("qvirl_safety_policy", "qvirl_safety_simulated") and k > 1:
                        continue
                    for threads in args.threads:
                        for mode in args.compiled:
                            compiled = mode == "compiled"
                            if compiled and (k not in args.compiled_ks or threads != 1):
                                continue
                            n = args.iterations if loss in CLASSIC else max(10, args.iterations // 10)
                            n = max(10, n // k) if k > 1 and loss not in CLASSIC else n
                            r = measure(loss, k, threads, compiled, bf16, n, warmup=3 if not compiled else 2)
                            name = key(loss, k, threads, compiled, bf16)
                            for field in ("it_per_s", "cpu_ms_per_it", "warmup_s"):
                                out[field][name] = round(r[field], 2)
                            print(f"{name:45s} {r['it_per_s']:8.1f} it/s  {r['cpu_ms_per_it']:7.2f} CPU ms/it  "
                                  f"(warm-up {r['warmup_s']:.0f} s)", flush=True)
    if args.json:
        path = Path(args.json)
        previous = json.loads(path.read_text()) if path.exists() else {}
        for field, value in out.items():
            if isinstance(value, dict):
                previous[field] = {**previous.get(field, {}), **value} if isinstance(previous.get(field), dict) else value
            else:
                previous[field] = value
        atomic_write_json(path, previous)


if __name__ == "__main__":
    main()
