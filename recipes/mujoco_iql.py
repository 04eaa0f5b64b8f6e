"""Offline imitation on MuJoCo by reward relabelling (Sec. 4.2, Table 1, the protocol of Lyu et al. 2024):
each reward model labels the dataset, TorchRL's IQL learns a policy from each labelling, normalised scores.

    python recipes/mujoco_iql.py task=Hopper-v4 dataset=medium 'seeds=[0,1,2]'

For the (task, dataset) row and each seed: the demonstration (``demonstration``: the dataset's top-return
trajectory, SEABO's choice, or a draw from the expert pool), QVIRL's posterior trained on it with the
dataset as the KL's unlabelled transitions, the labellings of ``rewards`` (QVIRL's μ_R and LCB
μ_R − κσ_R through :class:`~torchrl_qvirl.envs.QVIRLReward`, SEABO's reward, the true reward, a constant)
with their reward-recovery figures (Spearman's ρ against the true reward), and BC on the demonstration.
Then one IQL member per (labelling, seed), all trained as one vmapped step, evaluated every ``eval.every``
steps on the same test episodes; the last evaluation is the score. Everything checkpoints under
``checkpoint.dir``: the same command resumes. Writes ``<results_dir>/<task>-<dataset>.json``.
"""
from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl.data import RelabelledReplay, load_demonstrations
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.record.provenance import provenance
from torchrl_qvirl.record.reward_recovery import reward_recovery
from torchrl_qvirl.trainers import TrainingLoop
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.iql import make_iql_members, make_iql_update

#: The config entries IQL's members depend on (their checkpoint's tag).
IQL_KEYS = ("task", "dataset", "seeds", "rewards", "demonstration", "num_expert_trajectories", "lcb_quantile",
            "scale_learned_rewards", "seabo", "qvirl", "iql")


@hydra.main(config_path="config", config_name="mujoco_iql", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from mujoco_iql_utils import (check_config, demonstration, evaluate_actor, evaluate_members, iql_config, make_labels,
                                  member_names, observation_standardizer, save_posterior, scale,
                                  trajectory_return_summary)
    from mujoco_offline_utils import train_bc, train_qvirl

    check_config(cfg)  # every problem at once, before any work
    torch.set_num_threads(cfg.threads)
    info = check_mujoco_env_name(cfg.task)
    env = make_mujoco_env(cfg.task)
    specs = dict(observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    row = f"{cfg.task}-{cfg.dataset}"
    dataset = load_demonstrations(Path(cfg.dataset_dir) / row, **specs)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
           "config": OmegaConf.to_container(cfg, resolve=True), "provenance": provenance(),
           "task": cfg.task, "dataset": cfg.dataset, "transitions": dataset.batch_size[0],
           "demonstrations": {}, "labels": {}, "bc": {}, "iql": {}}
    results = Path(cfg.results_dir) / f"{row}.json"
    start = time.perf_counter()

    # 1. per seed: the demonstration, QVIRL's posterior, the labellings, BC
    columns = []
    for seed in cfg.seeds:
        demos = demonstration(cfg, dataset, seed)
        demo_return = float(demos["next", "reward"].sum()) / cfg.num_expert_trajectories
        out["demonstrations"][f"seed{seed}"] = {"transitions": demos.batch_size[0], "return": demo_return}
        trained = {}

        def posterior(seed=seed, demos=demos):
            if "loss" not in trained:
                part = f"{row}/{cfg.demonstration}/qvirl-seed{seed}"
                trained["loss"], _, _ = train_qvirl(cfg, cfg.task, env.action_spec, demos, dataset, seed, part)
                trained["path"] = str(save_posterior(cfg, trained["loss"], env, seed))
            return trained["loss"]

        for reward in cfg.rewards:
            labels, prov = make_labels(cfg, reward, seed, dataset, demos, posterior)
            factor = scale(cfg, reward, dataset, labels)
            columns.append(labels * factor)
            out["labels"][f"{reward}/seed{seed}"] = {
                "scale": factor, "recovery": reward_recovery(dataset, labels),
                "trajectory_returns": trajectory_return_summary(dataset, labels), "provenance": prov}
        bc, _ = train_bc(cfg, cfg.task, env.action_spec, demos, dataset, seed, f"{row}/{cfg.demonstration}/bc-seed{seed}")
        out["bc"][f"seed{seed}"] = evaluate_actor(cfg, bc)
        print(f"{row} seed {seed}: demonstration return {demo_return:.1f}, BC {out['bc'][f'seed{seed}']['normalised']:.1f}; "
              + ", ".join(f"{k} rho {v['recovery']['transition_spearman']:.2f}" for k, v in out["labels"].items()
                          if k.endswith(f"seed{seed}")), flush=True)
        atomic_write_json(results, out)

    # 2. IQL: one member per (labelling, seed), one vmapped step
    if not cfg.iql.train:
        out["seconds"] = time.perf_counter() - start
        atomic_write_json(results, out)
        print(f"wrote {results} (iql.train=false: no IQL)")
        return out
    members = member_names(cfg)
    seeds = [seed for _, seed in members]
    replay = RelabelledReplay(dataset, torch.stack(columns), batch_size=cfg.iql.batch_size, seeds=seeds,
                              squeeze=len(members) == 1)
    iql = iql_config(cfg)
    module = make_iql_members(info.obs_dim, env.action_spec, iql, seeds, standardizer=observation_standardizer(cfg, dataset))
    update, optimizer, scheduler = make_iql_update(module, iql)  # IQL loss, Adam, Polyak targets, the actor's schedule
    losses = lambda: [module.member(i) for i in range(len(members))] if len(members) > 1 else [module]  # noqa: E731
    with TrainingLoop(iql.iterations, stateful={"loss": module, "optimizer": optimizer, "scheduler": scheduler, "replay": replay},
                      checkpoint=config_checkpointer(cfg, f"{row}/{cfg.demonstration}/iql", keys=IQL_KEYS),
                      evaluate=lambda step: evaluate_members(cfg, losses(), step), evaluate_every=cfg.eval.every,
                      summarise=lambda it, out, extra: {k: v.detach().float().mean().item() for k, v in out.items()},
                      log_every=5000, progress=cfg.progress, desc=f"iql x{len(members)}", prefix="iql") as loop:
        for step in loop:
            batch = replay.sample()      # a batch of every member's own reward column
            loop.record(*update(batch))  # one vmapped step of all members; the evaluations run inside the loop
    stats = loop.result()
    final = stats["evaluations"][-1]
    for reward, seed in members:
        key = f"{reward}/seed{seed}"
        out["iql"][key] = {"reward": reward, "seed": seed, "normalised": final[key], "returns": final["returns"][key],
                           "curve": [[e["iteration"], e[key]] for e in stats["evaluations"]]}
    out["iql_timing"] = {"members": len(members), "iterations": cfg.iql.iterations,
                         "iterations_per_second": (iql.iterations - (stats["resumed_from"] or 0)) / stats["seconds"],
                         "resumed_from": stats["resumed_from"]}
    out["seconds"] = time.perf_counter() - start
    atomic_write_json(results, out)
    print(f"wrote {results}")
    return out


if __name__ == "__main__":
    main()
