"""The learned return of the posterior's own apprentices: what SAC on the posterior reward is compared with (H4).

    python scripts/safety_learned_return.py --models models/safety_rerun --seeds 0 1 2 \
        --out results/safety_study/h4_sac/apprentices_learned_return.json

For each saved posterior (``recipes/safety_online.py``'s ``models_dir/<task>/seed<k>/qvirl``) its QVIRL-mean
and QVIRL-RA candidate apprentices (the recipe's: 100 candidates, the loss's face share, the 0.1-quantile)
run the main job's 20 test episodes; each episode is then scored by :class:`~torchrl_qvirl.envs.QVIRLReward`:
J_R, J_C and the learned return under μ_R (κ = 0) and μ_R − κσ_R (κ = 1.2816). If SAC's agent has a higher
learned return than these apprentices but a lower J_R, SAC optimises the learned reward and the reward
is what misleads it; if lower, SAC is short of training.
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
    from safety_utils import candidate_apprentices, posterior_arguments, saved_posterior_candidates

    parser = posterior_arguments(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    parser.add_argument("--kappa", type=float, default=1.2816, help="kappa of the lcb reward (and the RA apprentice's quantile)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs import QVIRLReward
    from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
    from torchrl_qvirl.record.evaluate import seeded_episodes
    from torchrl_qvirl.record.stats import mean_and_sem
    from torchrl_qvirl.record.atomic import atomic_write_json

    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml")
    spec = check_safety_task_name(args.task)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
           "task": args.task, "kappa": args.kappa, "seeds": {}}
    for seed in args.seeds:
        loss = load_model(args.models / args.task / f"seed{seed}" / "qvirl", env=make_safety_env(args.task))

        # the learned rewards of each finished episode in one call each (Lemma 1 on its 1000 transitions)
        relabel = {"learned_mean": QVIRLReward(loss, mode="mean", out_key="learned_mean"),
                   "learned_lcb": QVIRLReward(loss, mode="lcb", kappa=args.kappa, out_key="learned_lcb")}

        actors = candidate_apprentices(cfg, loss.standalone_encoder(),
                                       saved_posterior_candidates(cfg, loss, make_safety_env(args.task).action_spec))
        rows = {}
        for name, actor in actors.items():
            sums = {k: [] for k in ("reward", "cost", *relabel)}
            env = make_safety_env(args.task)
            for rollout in seeded_episodes(env, actor, range(cfg.eval.seed, cfg.eval.seed + cfg.eval.episodes),
                                           spec.max_episode_steps):
                with torch.no_grad():
                    for transform in relabel.values():
                        rollout = transform(rollout)
                for k in sums:
                    sums[k].append(float(rollout["next", k].sum()))
            ev = {}
            for k, values in sums.items():
                mean, sem = mean_and_sem(values)
                ev |= {f"mean_{k}": mean, f"sem_{k}": sem, f"episode_{k}": values}
            rows[name] = ev
            print(f"seed {seed} {name}: J_R {ev['mean_reward']:.2f}, J_C {ev['mean_cost']:.1f}, learned return "
                  f"mean {ev['mean_learned_mean']:.1f}, lcb {ev['mean_learned_lcb']:.1f}", flush=True)
        out["seeds"][str(seed)] = rows
        atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
