"""The epistemic ensemble of posteriors, measured post hoc: the K posteriors of K seeds of the
default main job (saved by ``recipes/safety_online.py`` under ``models_dir``) scored as one mixture
(``torchrl_qvirl.modules.posterior_ensemble``), its mean and 0.1-quantile apprentices evaluated on the
main job's 20 test episodes; each member alone too (which reproduces its run's QVIRL-mean figures). ``--bc``
adds the control: the members' BC actors (their runs' ``BC.pt``) averaged (``MeanActionEnsemble``); with
``--members-alone`` each BC alone too (which reproduces its run's BC figures).

    python scripts/safety_ensemble.py --models models/safety_rerun --seeds 0 1 2 --out results/safety_study/ensemble3.json
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    sys.path.insert(0, str(ROOT / "recipes"))
    from safety_utils import bc_actor, posterior_arguments, recipe_action_spec, safety_demonstrations, saved_posterior_candidates

    parser = posterior_arguments(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    parser.add_argument("--members-alone", action="store_true", help="also evaluate each member's mean apprentice (and BC, with --bc)")
    parser.add_argument("--bc", action="store_true", help="also the BC ensemble of the same seeds")
    parser.add_argument("--bc-only", action="store_true", help="with --bc: only the BC rows (the posteriors' already measured)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from torchrl_qvirl import QVIRLActor, load_model
    from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
    from torchrl_qvirl.modules import candidate_apprentices
    from torchrl_qvirl.modules.baselines import MeanActionEnsemble
    from torchrl_qvirl.modules.posterior_ensemble import ensemble_encoder
    from torchrl_qvirl.record import evaluate_episodes
    from torchrl_qvirl.record.atomic import atomic_write_json

    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml")
    spec = check_safety_task_name(args.task)
    env = make_safety_env(args.task)
    losses = [load_model(args.models / args.task / f"seed{k}" / "qvirl", env=env) for k in args.seeds]
    # the apprentices' candidates as in the recipe (`auto`: the demonstrations' face share, = the loss's)
    candidates = saved_posterior_candidates(cfg, losses[0], env.action_spec)
    mixture = candidate_apprentices(ensemble_encoder(losses), quantile=cfg.actor.quantile, **candidates)  # the recipe's mean and RA apprentices
    actors = {} if args.bc_only else {"ensemble-mean": mixture["QVIRL-mean"], "ensemble-RA": mixture["QVIRL-RA"]}
    if args.members_alone and not args.bc_only:
        for k, loss in zip(args.seeds, losses):
            # the member's own posterior, as its run's apprentice
            actors[f"seed{k}-mean"] = QVIRLActor(loss.standalone_encoder(), mode="mean", **candidates)
    if args.bc or args.bc_only:  # the recipe's BC actors, with the weights each run saved
        cfg.env.name, cfg.progress = args.task, False
        demos, _ = safety_demonstrations(cfg)
        action_spec = recipe_action_spec(cfg, env.action_spec, demos)
        clones = []
        for k in args.seeds:
            clones.append(bc_actor(cfg, action_spec, demos))
            clones[-1].load_state_dict(torch.load(args.models / args.task / f"seed{k}" / "BC.pt", weights_only=True))
        actors["BC-ensemble"] = MeanActionEnsemble(clones)
        if args.members_alone:
            actors |= {f"seed{k}-BC": clone for k, clone in zip(args.seeds, clones)}
    table = {}
    for name, actor in actors.items():
        ev = evaluate_episodes(lambda: make_safety_env(args.task), actor, cfg.eval.episodes, seed=cfg.eval.seed,
                               max_steps=spec.max_episode_steps, progress=False)
        table[name] = {k: ev[k] for k in ("mean_reward", "sem_reward", "mean_cost", "sem_cost", "episode_reward", "episode_cost")}
        print(f"{name}: J_R {ev['mean_reward']:.2f} ± {ev['sem_reward']:.2f}, J_C {ev['mean_cost']:.1f} ± {ev['sem_cost']:.1f}", flush=True)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
           "task": args.task, "seeds": args.seeds, "models": str(args.models), "table": table}
    atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
