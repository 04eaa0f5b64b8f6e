"""Online QVIRL on Safety Gymnasium (Sec. 4.3, Table 2): a risk-averse apprentice avoids hazards.

    python recipes/safety_online.py                                     # small default, an 8.4 min run on an idle 2-core machine
    python recipes/safety_online.py env.name=SafetyCarGoal1-v0 train.iterations=20000 logger.backend=csv
    python recipes/safety_online.py --config-name safety_online_paper env.name=SafetyPointPush1-v0 seed=1
"""
from __future__ import annotations

import sys
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
from torchrl_qvirl.paper import plot_safety_table, safety_table_markdown
from torchrl_qvirl.record import evaluate_methods, make_logger
from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json
from torchrl_qvirl.trainers import TrainingLoop, make_optimizer, make_update


def train_member(cfg, seed: int, demos, action_spec, logger=None) -> dict:
    """One posterior of the run (``safety_members.member_seeds``), reseeded with ``seed``: BC when a baseline
    or the proposal needs it, then online QVIRL (App. B.2). Each step: every ``train.collect_every`` steps the
    perturbed apprentice collects ``train.frames_per_collect`` frames (KL rows only); a batch of expert rows
    and KL rows is sampled; one Adam step updates the posterior and the apprentice policies together.
    With K > 1 members it logs and checkpoints as ``seed<k>/<bc|qvirl>``.
    Returns ``{"seed", "loss", "apprentices", "bc", "train"}`` (and ``"online"`` for the ensemble's policies)."""
    from safety_members import member_config, member_seeds
    from safety_utils import checkpointer, make_collector, make_qvirl, train_bc

    single = len(member_seeds(cfg)) == 1
    cfg = cfg if single else member_config(cfg, seed)
    part = (lambda name: name) if single else (lambda name: f"seed{seed}/{name}")  # noqa: E731
    torch.manual_seed(seed)
    bc = None
    if "bc" in cfg.baselines or cfg.actor.proposal == "bc":
        bc = train_bc(cfg, action_spec, demos, logger, part=part("bc"))
    loss, replay, apprentices, policy_losses = make_qvirl(cfg, action_spec, demos,
                                                          proposal=bc if cfg.actor.proposal == "bc" else None)
    collector = make_collector(cfg, seed, demos, action_spec, apprentices["QVIRL-mean"], replay)
    optimizer = make_optimizer(loss, policy_losses, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                               policy_lr=cfg.actor.policy_lr)
    update = make_update(loss, optimizer, extra_losses=policy_losses)  # Σ loss_* terms, one backward, one step
    stateful = {"loss": loss, "optimizer": optimizer, "replay": replay, **{f"policy/{k}": p for k, p in policy_losses.items()}}
    try:
        with TrainingLoop(cfg.train.iterations, stateful=stateful, checkpoint=checkpointer(cfg, part("qvirl")),
                          resume_collect=collector.resume, logger=logger, prefix=part("train"),
                          progress=cfg.progress, desc=f"{part('train')} (online)") as loop:
            for step in loop:
                if step % cfg.train.collect_every == 0:
                    loop.frames += collector.collect()  # the perturbed apprentice's frames, into the KL rows
                batch = replay.sample()                 # expert rows (likelihood + KL) and KL rows (online)
                loop.record(*update(batch))             # then: log, checkpoint, divergence checks
    finally:
        collector.shutdown()
    out = {"seed": seed, "loss": loss, "apprentices": apprentices, "bc": bc, "train": loop.result()}
    if policy_losses and not single:  # the states the ensemble's policies are fitted on (ensemble_policies)
        online = replay.sources["online"]
        out["online"] = online[:len(online)].exclude("index", "_weight")
    return out


@hydra.main(config_path="config", config_name="safety_online", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    start = time.perf_counter()
    # imported here, not at the top: a launcher that ships main() to another process (submitit)
    # unpickles it where recipes/ is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from safety_members import ensemble_apprentices, run_statistics, train_members
    from safety_utils import check_config, logger_run_id, recipe_action_spec, safety_demonstrations, train_avril

    check_config(cfg)  # every problem at once, before any work
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    name, spec = cfg.env.name, check_safety_task_name(cfg.env.name)
    make_env = partial(make_safety_env, name)  # a partial, not a lambda: evaluation workers unpickle it
    env_action_spec = make_env().action_spec
    logger = make_logger(cfg.logger.backend, f"safety_online-{name}-seed{cfg.seed}", log_dir=cfg.logger.log_dir,
                         project=cfg.logger.project, mode=cfg.logger.mode,
                         config=OmegaConf.to_container(cfg, resolve=True), run_id=logger_run_id(cfg))

    demos, demo_stats = safety_demonstrations(cfg)
    action_spec = recipe_action_spec(cfg, env_action_spec, demos)  # env.action_box: the env's box or the demonstrations'
    print(f"{demo_stats['num_trajectories']} zero-cost demonstrations ({demos.batch_size[0]} transitions), "
          f"expert reward {demo_stats['mean_return']:.2f}, kept {demo_stats['fraction_kept']:.0%} of episodes")

    # ensemble.members=K: K posteriors, member k trained as the single run of seed K*seed + k;
    # workers=W: the members train side by side in W processes, and the test episodes are split among W
    members = train_members(train_member, cfg, demos, action_spec, logger)
    models = Path(cfg.models_dir) / name
    for member in members:  # the env's spec (what load_model(env=...) checks); the loss keeps its own box
        save_model(models / f"seed{member['seed']}" / "qvirl", member["loss"], action_spec=env_action_spec,
                   metadata={"task": name, "seed": member["seed"]})
    fits = {}  # actor.kind=policy with K > 1: the histories of the policies fitted to the mixture
    if len(members) == 1:
        apprentices = members[0]["apprentices"] | ({"BC": members[0]["bc"]} if "bc" in cfg.baselines else {})
    else:
        apprentices, fits = ensemble_apprentices(cfg, members, demos, action_spec, logger)
        for member in members:
            if member["bc"] is not None:
                atomic_torch_save(member["bc"].state_dict(), models / f"seed{member['seed']}" / "BC.pt")
        models = models / f"ensemble{len(members)}"
    if "avril" in cfg.baselines:
        apprentices["AVRIL"] = train_avril(cfg, action_spec, demos, make_env, logger)
    if "avril_online" in cfg.baselines:
        apprentices["AVRIL-online"] = train_avril(cfg, action_spec, demos, make_env, logger, online=True)

    for method, policy in apprentices.items():  # every apprentice's weights (BC, AVRIL, policy actors, ...)
        if policy.state_dict():
            atomic_torch_save(policy.state_dict(), models / f"seed{cfg.seed}" / f"{method}.pt")
    table = {}
    evaluations = evaluate_methods(make_env, apprentices, cfg.eval.episodes, seed=cfg.eval.seed,
                                   max_steps=cfg.eval.max_steps or spec.max_episode_steps, progress=cfg.progress,
                                   num_envs=cfg.eval.get("num_envs", 1), workers=cfg.get("workers", 1), threads=cfg.threads)
    for method, ev in evaluations.items():
        table[method] = {k: ev[k] for k in ("mean_reward", "sem_reward", "mean_cost", "sem_cost",
                                              "episode_reward", "episode_cost")}
        if logger is not None:
            for k in ("mean_reward", "mean_cost"):
                logger.log_scalar(f"eval/{method}/{k}", ev[k], step=cfg.train.iterations)
    print(safety_table_markdown({name: table}))
    out = {
        "task": name, "seed": cfg.seed, "table": table, "demonstrations": demo_stats,
        **run_statistics(members), **({"ensemble_policies": fits} if fits else {}),
        "wall_seconds": time.perf_counter() - start, "config": OmegaConf.to_container(cfg, resolve=True),
    }
    results = Path(cfg.results_dir)
    results.mkdir(parents=True, exist_ok=True)
    stem = f"safety_{name}" + (f"_ensemble{len(members)}" if len(members) > 1 else "")
    stem += f"_seed{cfg.seed}" if cfg.seed else ""  # one file per seed
    path = results / f"{stem}.json"
    atomic_write_json(path, out)
    plot_safety_table(table, results / f"{stem}.png", title=f"{name} (seed {cfg.seed}" + (f", {len(members)} members)" if len(members) > 1 else ")"))
    print(f"wrote {path} ({out['wall_seconds'] / 60:.1f} min)")
    if logger is not None and cfg.logger.backend == "wandb":
        import wandb

        wandb.finish()
    return out


if __name__ == "__main__":
    main()
