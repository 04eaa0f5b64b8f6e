"""SAC on QVIRL's reward posterior in Safety Gymnasium (App. D.1 in continuous form).

    python recipes/safety_reward_sac.py                                  # posteriors 0-2 (one posterior each)
    python recipes/safety_reward_sac.py seeds=[0] sac.total_frames=20000 posteriors_dir=models/safety_rerun

For each posterior seed k (saved by ``recipes/safety_online.py`` under ``posteriors_dir/<task>/seed<k>/qvirl``)
and each agent ``name: kappa``: TorchRL's SAC trains online on the task with its reward replaced by
μ_R − κσ_R (:class:`~torchrl_qvirl.envs.QVIRLReward`, Lemma 1 on each transition, applied to each collected
batch as the collector's ``postproc``; the true reward never reaches the buffer), keeps the weights
with the best *learned* return, and those weights' J_R / J_C (the task's own reward and cost) are
measured on the main job's test episodes. SAC acts in the box the posterior learned its reward in
(``env.action_box=posterior``, :class:`~torchrl_qvirl.envs.ActionBox`: SafetyCarGoal1's demonstrations'
box; on SafetyPointGoal1 the env's own). Results: ``results_dir/<task>_seed<k>.json`` and a table over
the seeds, ``results_dir/<task>.md``.
"""
from __future__ import annotations

import json
import shlex
import sys
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import load_model
from torchrl_qvirl.envs import ActionBox, QVIRLReward
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
from torchrl_qvirl.modules.action_box import action_box
from torchrl_qvirl.record import evaluate_episodes, make_logger
from torchrl_qvirl.paper import safety_table_markdown
from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json, atomic_write_text
from torchrl_qvirl.paper.safety import pool_seeds
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.sac import SACConfig, train_sac


def posterior_box_env(name: str, posterior=None, seed: int | None = None):
    """The task's env; with ``posterior``, acting only in that posterior's action box (:class:`ActionBox`;
    the demonstrations' box when safety_online ran with ``env.action_box=demonstrations``, where its reward
    was learned; nothing is added where that box is the env's own)."""
    env = make_safety_env(name, seed=seed)
    if posterior is not None:
        low, high = action_box(env.action_spec)
        if not (torch.equal(posterior.action_low, low) and torch.equal(posterior.action_high, high)):
            env.append_transform(ActionBox(posterior.action_low, posterior.action_high))
    return env


@hydra.main(config_path="config", config_name="safety_reward_sac", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see safety_online.py
    from config_checks import check_safety_reward_sac

    check_safety_reward_sac(cfg)  # every problem at once, before any work
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    torch.set_num_threads(cfg.threads)
    name, spec = cfg.env.name, check_safety_task_name(cfg.env.name)
    max_steps = cfg.eval.max_steps or spec.max_episode_steps
    sac_cfg = SACConfig(**OmegaConf.to_container(cfg.sac))
    results = Path(cfg.results_dir)
    for seed in cfg.seeds:
        posterior = load_model(Path(cfg.posteriors_dir) / name / f"seed{seed}" / "qvirl", env=make_safety_env(name))
        make_env = partial(posterior_box_env, name, posterior if cfg.env.get("action_box", "posterior") == "posterior" else None)
        table, runs = {}, {}
        for agent, kappa in cfg.agents.items():
            mode = "lcb" if kappa > 0 else "mean"

            # the true reward kept, the learned one written beside it, an episode at a time (the same values as
            # QVIRLReward(out_key="learned_reward") in the env, without one Lemma-1 call per step)
            learned = QVIRLReward(posterior, mode=mode, kappa=kappa, out_key="learned_reward")

            def learned_return(actor, learned=learned) -> float:  # selection never sees the true reward
                return evaluate_episodes(make_env, actor, cfg.score.episodes, seed=cfg.score.seed, max_steps=max_steps,
                                         sum_keys=("learned_reward",), postproc=learned)["mean_learned_reward"]

            logger = make_logger(cfg.logger.backend, f"safety_reward_sac-{name}-seed{seed}-{agent}",
                                 log_dir=cfg.logger.log_dir, project=cfg.logger.project, mode=cfg.logger.mode,
                                 config=OmegaConf.to_container(cfg, resolve=True))
            start = time.perf_counter()
            # the collected batches' reward replaced by the posterior's, a batch at a time (the same values as an env
            # transform, ~10x cheaper than one Lemma-1 call per step)
            relabel = QVIRLReward(posterior, mode=mode, kappa=kappa)
            actor, run = train_sac(name, sac_cfg, learned_return, seed=int(seed), postproc=relabel,
                                   create_env=lambda s: make_env(seed=s),
                                   progress=cfg.progress, logger=logger, desc=f"SAC on {agent} reward, seed {seed}",
                                   checkpoint=config_checkpointer(cfg, f"{name}/seed{seed}/{agent}",
                                                                  keys=("env", "posteriors_dir", "agents", "sac", "score")))
            ev = evaluate_episodes(make_env, actor, cfg.eval.episodes, seed=cfg.eval.seed, max_steps=max_steps,
                                   sum_keys=("reward", "cost", "learned_reward"), postproc=learned,
                                   progress=cfg.progress, desc=agent)
            atomic_torch_save(actor.state_dict(), Path(cfg.models_dir) / name / f"seed{seed}" / f"{agent}.pt")
            table[agent] = {k: ev[k] for k in ("mean_reward", "sem_reward", "mean_cost", "sem_cost",
                                                "episode_reward", "episode_cost")}
            runs[agent] = {"kappa": float(kappa), "mode": mode, "learned_return": ev["mean_learned_reward"],
                           "selected_at_frames": run["selected_at_frames"], "frames": run["frames"],
                           "best_learned_score": run["best_score"], "score_history": run["history"],
                           "seconds": round(time.perf_counter() - start, 1)}
            print(f"{name} seed {seed} {agent}: J_R {ev['mean_reward']:.2f}, J_C {ev['mean_cost']:.1f}, "
                  f"learned return {ev['mean_learned_reward']:.1f}")
        atomic_write_json(results / f"{name}_seed{seed}.json",
                          {"task": name, "seed": int(seed), "command": command, "table": table, "runs": runs,
                           "config": OmegaConf.to_container(cfg, resolve=True)})
    # the table pools every seed file of the task in results_dir, so seeds run as separate processes
    # (``seeds=[k]`` each, or a hydra multirun) end in one table
    files = sorted(results.glob(f"{name}_seed*.json"))
    parts = [json.loads(f.read_text()) for f in files]
    pooled = pool_seeds([p["table"] for p in parts])
    commands = sorted({p["command"] for p in parts})
    text = (f"# SAC on the QVIRL reward posterior, {name}\n\nSeeds {[p['seed'] for p in parts]} "
            f"(mean ± s.e. over seeds; one seed: over its test episodes), from\n\n"
            + "".join(f"    {c}\n" for c in commands) + "\n" + safety_table_markdown({name: pooled}) + "\n")
    atomic_write_text(results / f"{name}.md", text)
    print(text)
    return {"table": pooled}


if __name__ == "__main__":
    main()
