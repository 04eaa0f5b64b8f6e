"""Classic-control strictly-batch imitation (Sec. 4.1, Fig. 2): QVIRL, AVRIL and BC.

    python recipes/classic_control.py envs=[CartPole-v1] num_trajectories=[1,3] seeds=10 train.iterations=5000
"""
from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json
from torchrl_qvirl.record.provenance import provenance
from torchrl_qvirl.data import load_demonstrations, sample_trajectories
from torchrl_qvirl.experts.classic import evaluate_policy
from torchrl_qvirl.envs.classic_control import check_classic_env_name, make_classic_env
from torchrl_qvirl.paper import classic_control_references, plot_classic_control
from torchrl_qvirl.paper.tables import PAPER_TARGETS
from torchrl_qvirl.trainers.offline import OfflineConfig, apprentice_actor, train_offline


@hydra.main(config_path="config", config_name="classic_control", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    # imported here, not at the top: a launcher that ships main() to another process (submitit)
    # unpickles it where recipes/ is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from classic_control_utils import check_config, checkpointer, held_out_draw

    check_config(cfg)  # every problem at once, before any work
    torch.set_num_threads(cfg.threads)
    records, runs = [], []
    for env_name in cfg.envs:
        info = check_classic_env_name(env_name)
        env = make_classic_env(env_name)
        pool = load_demonstrations(Path(cfg.demo_dir) / env_name, observation_spec=env.observation_spec["observation"],
                                   action_spec=env.action_spec)
        train_cfg = OfflineConfig(**{**OmegaConf.to_container(cfg.train), "prior_scale": info.prior_scale})
        train_cfg.num_cells = tuple(train_cfg.num_cells)
        for n_traj in cfg.num_trajectories:
            demos = [sample_trajectories(pool, n_traj, seed=s) for s in range(cfg.seeds)]
            for method in cfg.methods:
                select = cfg.held_out.trajectories > 0 and method in cfg.held_out.methods
                held_out = [held_out_draw(pool, d, cfg.held_out.trajectories, seed=10_000 + s) for s, d in enumerate(demos)] if select else None
                members, stats = train_offline(method, demos, info.obs_dim, info.num_actions, train_cfg,
                                               seed=n_traj, progress=cfg.progress,
                                               checkpoint=checkpointer(cfg, f"{env_name}/{method}-{n_traj}traj"),
                                               held_out=held_out, held_out_every=cfg.held_out.every)
                runs.append({"env": env_name, "method": method, "n_traj": n_traj, **{k: stats[k] for k in ("seconds", "iterations_per_second")}})
                variants = [(method, members, [cfg.train.iterations] * len(members))]
                if select:  # the same run's members at their best held-out score, evaluated on the same test episodes
                    h = stats["held_out"]
                    variants.append((f"{method}-held-out", h["members"], h["best_step"]))
                    runs[-1]["held_out"] = {k: h[k] for k in ("best_step", "best_accuracy", "curve")}
                for label, trained, lengths in variants:
                    for seed, member in enumerate(trained):
                        model_path = Path(cfg.models_dir) / env_name / f"{label}-{n_traj}traj" / f"seed{seed}"
                        if method == "qvirl":  # the posterior, reloadable with load_model(path, env=...)
                            save_model(model_path, member, env=env, metadata={"env": env_name, "n_traj": n_traj, "seed": seed})
                        else:
                            atomic_torch_save(member.state_dict(), model_path.with_suffix(".pt"))
                        start = time.perf_counter()
                        ev = evaluate_policy(env_name, apprentice_actor(method, member, spec=env.action_spec),
                                             cfg.eval_episodes, seed=cfg.eval_seed + 1000 * seed)
                        records.append({
                            "env": env_name, "method": label, "n_traj": n_traj, "seed": seed, "iterations": lengths[seed],
                            "mean_return": ev["mean_reward"], "returns": ev["episode_reward"],
                            "train_seconds": stats["seconds"] / len(members), "eval_seconds": time.perf_counter() - start,
                        })
                for label, _, lengths in variants:
                    means = [r["mean_return"] for r in records if (r["env"], r["method"], r["n_traj"]) == (env_name, label, n_traj)]
                    speed = ("restored from its checkpoint" if stats["resumed_from"] == cfg.train.iterations
                             else f"{stats['iterations_per_second']:.0f} vmapped it/s")
                    print(f"{env_name} {label} n_traj={n_traj}: mean return {sum(means) / len(means):.1f} "
                          f"at {min(lengths)}-{max(lengths)} iterations ({speed} over {len(members)} seeds)")
    out = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "provenance": provenance(),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "references": {name: classic_control_references(name) for name in cfg.envs},
        "paper_targets": PAPER_TARGETS,
        "runs": runs,
        "records": records,
    }
    path = Path(cfg.results_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, out, indent=None)
    plot_classic_control(out, cfg.plot_path)
    print(f"wrote {path} and {cfg.plot_path}")
    return out


if __name__ == "__main__":
    main()
