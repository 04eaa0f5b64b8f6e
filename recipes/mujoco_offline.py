"""Offline imitation on MuJoCo with unlabelled data (Sec. 4.2, Table 1): QVIRL vs BC, normalised scores.

    python recipes/mujoco_offline.py tasks=[Hopper-v4] datasets=[medium] seeds=1 qvirl.iterations=20000

For each task, dataset and seed: one expert trajectory (``expert_dir/<task>``) is the demonstration and
the dataset (``dataset_dir/<task>-<dataset>``) the unlabelled transitions of the KL term; QVIRL (the
paper's settings) and BC are trained, QVIRL's apprentice made (``actor.kind``: candidates, the
paper's argmax over uniform actions, or a TanhNormal policy trained on the posterior; ``actor.mode``:
the mean or the LCB / quantile score of Eq. 11), the greedy apprentices evaluated on
``eval.episodes`` episodes, and the normalised scores 100·(return − random)/(expert − random) written
with D4RL's reference returns (and against our own expert when ``results/experts/<task>.json`` exists).
"""
from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.data import load_demonstrations, sample_trajectories
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.record import evaluate_episodes, merge_results
from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json, atomic_write_text
from torchrl_qvirl.paper.mujoco import mujoco_table_markdown, normalised_score


@hydra.main(config_path="config", config_name="mujoco_offline", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from mujoco_offline_utils import check_config, make_apprentice, train_bc, train_qvirl

    check_config(cfg)  # every problem at once, before any work
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    torch.set_num_threads(cfg.threads)
    out = {"command": command, "config": OmegaConf.to_container(cfg, resolve=True), "rows": []}
    for task in cfg.tasks:
        info = check_mujoco_env_name(task)
        env = make_mujoco_env(task)
        specs = dict(observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
        experts = load_demonstrations(Path(cfg.expert_dir) / task, **specs)
        own = Path("results/experts") / f"{task}.json"
        own_expert = json.loads(own.read_text())["mean_return"] if own.exists() else None
        for kind in cfg.datasets:
            unlabelled = load_demonstrations(Path(cfg.dataset_dir) / f"{task}-{kind}", **specs)
            row = {"task": task, "dataset": kind, "apprentice": cfg.actor.kind, "apprentice_mode": cfg.actor.mode,
                   "unlabelled_transitions": unlabelled.batch_size[0]}
            for seed in range(cfg.seeds):
                demos = sample_trajectories(experts, cfg.num_expert_trajectories, seed=seed)
                start = time.perf_counter()
                loss, policy, _ = train_qvirl(cfg, task, env.action_spec, demos, unlabelled, seed, f"{task}-{kind}/qvirl-seed{seed}")
                apprentice, policy, _ = make_apprentice(cfg, task, env.action_spec, demos, unlabelled, loss, policy, seed,
                                                        f"{task}-{kind}/policy-seed{seed}")
                bc, _ = train_bc(cfg, task, env.action_spec, demos, unlabelled, seed, f"{task}-{kind}/bc-seed{seed}")
                models = Path(cfg.models_dir) / f"{task}-{kind}" / f"seed{seed}"
                save_model(models / "qvirl", loss, env=env, metadata={"task": task, "dataset": kind, "seed": seed})
                atomic_torch_save(bc.state_dict(), models / "bc.pt")
                if policy is not None:
                    atomic_torch_save(policy.state_dict(), models / "qvirl_policy.pt")
                apprentices = {"QVIRL": apprentice, "BC": bc}
                for method, actor in apprentices.items():
                    ev = evaluate_episodes(lambda: make_mujoco_env(task), actor, cfg.eval.episodes, seed=cfg.eval.seed,
                                           max_steps=info.max_episode_steps, sum_keys=("reward",))
                    returns = ev["episode_reward"]
                    mean = sum(returns) / len(returns)
                    entry = row.setdefault(method, {"returns": [], "normalised_d4rl": [], "normalised_own_expert": []})
                    entry["returns"].append(returns)
                    entry["normalised_d4rl"].append(normalised_score(mean, info.d4rl_random_return, info.d4rl_expert_return))
                    if own_expert is not None:
                        entry["normalised_own_expert"].append(normalised_score(mean, info.d4rl_random_return, own_expert))
                print(f"{task} {kind} seed {seed}: QVIRL {row['QVIRL']['normalised_d4rl'][-1]:.1f}, "
                      f"BC {row['BC']['normalised_d4rl'][-1]:.1f} (normalised; {time.perf_counter() - start:.0f} s)")
            out["rows"].append(row)
            atomic_write_json(Path(cfg.results_path), out)  # after every row: a crash keeps the finished ones
    table = mujoco_table_markdown(merge_results([out]))
    atomic_write_text(Path(cfg.table_path), table)
    print(table)
    print(f"wrote {cfg.results_path} and {cfg.table_path}")
    return out


if __name__ == "__main__":
    main()
