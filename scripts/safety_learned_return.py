"""The learned return of the posterior's own apprentices: what SAC on the posterior reward is compared with.

    python scripts/safety_learned_return.py --models models/safety_rerun --seeds 0 1 2 \
        --out results/safety_study/reward_sac/apprentices_learned_return.json

For each saved posterior (``recipes/safety_online.py``'s ``models_dir/<task>/seed<k>/qvirl``) its QVIRL-mean
and QVIRL-RA apprentices run the main job's 20 test episodes: ``--apprentices candidates`` (the recipe's
candidate apprentices: 100 candidates, the loss's face share, the 0.1-quantile), or ``policy`` (the TanhNormal
policies the run saved beside it, ``QVIRL-mean.pt`` / ``QVIRL-RA.pt``, for ``actor.kind=policy`` runs); each episode is then scored by :class:`~torchrl_qvirl.envs.QVIRLReward`:
J_R, J_C and the learned return under μ_R (κ = 0) and μ_R − κσ_R (κ = 1.2816). If SAC's agent has a higher
learned return than these apprentices but a lower J_R, SAC optimises the learned reward and the reward
is what misleads it; if lower, SAC is short of training.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from functools import partial
from pathlib import Path

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    sys.path.insert(0, str(ROOT / "recipes"))
    from safety_utils import (make_apprentice_policies, posterior_arguments, recipe_action_spec, safety_demonstrations,
                              saved_posterior_candidates)

    parser = posterior_arguments(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    parser.add_argument("--kappa", type=float, default=1.2816, help="kappa of the lcb reward (and the RA apprentice's quantile)")
    parser.add_argument("--apprentices", choices=("candidates", "policy"), default="candidates",
                        help="the posterior's candidate apprentices, or the policies its run saved (actor.kind=policy)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs import QVIRLReward
    from torchrl_qvirl.modules import candidate_apprentices
    from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
    from torchrl_qvirl.record.evaluate import evaluate_episodes
    from torchrl_qvirl.record.atomic import atomic_write_json

    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml")
    cfg.env.name, cfg.progress = args.task, False
    spec = check_safety_task_name(args.task)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
           "task": args.task, "kappa": args.kappa, "apprentices": args.apprentices, "seeds": {}}
    make_env = partial(make_safety_env, args.task)
    for seed in args.seeds:
        folder = args.models / args.task / f"seed{seed}"
        loss = load_model(folder / "qvirl", env=make_env())
        learned = {"learned_mean": QVIRLReward(loss, mode="mean", out_key="learned_mean"),
                   "learned_lcb": QVIRLReward(loss, mode="lcb", kappa=args.kappa, out_key="learned_lcb")}

        def relabel(rollout):  # the learned rewards of each finished episode, one call each (Lemma 1, 1000 transitions)
            for transform in learned.values():
                rollout = transform(rollout)
            return rollout

        if args.apprentices == "candidates":
            actors = candidate_apprentices(loss.standalone_encoder(), quantile=cfg.actor.quantile,
                                           **saved_posterior_candidates(cfg, loss, make_env().action_spec))
        else:  # the run's own policies: built as the recipe builds them, then its saved weights
            demos, _ = safety_demonstrations(cfg)
            actors, _ = make_apprentice_policies(cfg, recipe_action_spec(cfg, make_env().action_spec, demos), demos,
                                                 loss.standalone_encoder())
            for name, actor in actors.items():
                actor.load_state_dict(torch.load(folder / f"{name}.pt", weights_only=True))
        rows = {}
        for name, actor in actors.items():
            ev = evaluate_episodes(make_env, actor, cfg.eval.episodes, seed=cfg.eval.seed, max_steps=spec.max_episode_steps,
                                   sum_keys=("reward", "cost", *learned), postproc=relabel)
            rows[name] = {k: ev[k] for k in ev if k.startswith(("mean_", "sem_", "episode_")) and k != "episode_lengths"}
            print(f"seed {seed} {name}: J_R {ev['mean_reward']:.2f}, J_C {ev['mean_cost']:.1f}, learned return "
                  f"mean {ev['mean_learned_mean']:.1f}, lcb {ev['mean_learned_lcb']:.1f}", flush=True)
        out["seeds"][str(seed)] = rows
        atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
