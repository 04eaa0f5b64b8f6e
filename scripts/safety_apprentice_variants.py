"""Other apprentices of the same saved posteriors, and how well each fits the expert's actions state by state.

    python scripts/safety_apprentice_variants.py --models models/safety_rerun --seeds 0 1 2 \
        --out results/safety_study/apprentice_variants/apprentice_variants.json

For each posterior that ``recipes/safety_online.py`` saved (``models_dir/<task>/seed<k>/qvirl``, with its ``BC.pt``)
every variant runs the main job's 20 test episodes (seeds 100000+i), as QVIRL-mean and as QVIRL-RA (0.1-quantile):

* ``candidates100``: the recipe's apprentice (100 fixed candidates, the loss's face share): reproduces the run's table;
* ``candidates1000``: the same with 1000 candidates (a finer argmax of Eq. 11);
* ``soft``: the Boltzmann mean of the 100 candidates, Σ_i softmax(α(μ_i − κσ_i)) a_i: the expert model of Eq. 9's
  expected action (what BC's L2 regression estimates) instead of its mode;
* ``bc_proposals``: 50 of the 100 candidates around the run's BC action (``QVIRLActor(proposal=...)``, std 0.2 of
  half the box), App. B.3's suggestion.

``--quantiles Q ...`` adds the RA apprentice at each quantile (``QVIRL-q<q>``, κ = Φ⁻¹(1 − q)) to every variant: a
post-hoc sweep of κ on the saved posteriors.

``--on-policy N`` adds, over the first N test episodes of QVIRL-mean and of BC, the distance of each one's action to
what the scripted expert would do in the same state (the privileged expert labels the apprentice's own states, as in
DAgger): the imitation error where each apprentice actually goes.

``--accuracy`` adds, at 2000 states of the training demonstrations and of held-out expert episodes (seeds 5000+),
the mean distance |a − a_E| of QVIRL-mean's and of BC's action to the expert's, the floor set by the nearest of the
100 candidates, and how often μ_Q ranks the expert's action above all 100 candidates.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
from safety_utils import (make_continuous_bc_actor, observation_standardizer, posterior_arguments,  # noqa: E402
                          saved_posterior_candidates)

from torchrl_qvirl import QVIRLActor, load_model  # noqa: E402
from torchrl_qvirl.data.safety_demos import safety_demonstration_pool  # noqa: E402
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env  # noqa: E402
from torchrl_qvirl.modules.actor import _CandidateSelector  # noqa: E402
from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402
from torchrl_qvirl.experts.safety import make_safety_expert  # noqa: E402
from torchrl_qvirl.record.evaluate import evaluate_episodes, seeded_episodes  # noqa: E402

VARIANTS = ("candidates100", "candidates1000", "soft", "bc_proposals")


def _selector(actor) -> _CandidateSelector:
    return next(m for m in actor.modules() if isinstance(m, _CandidateSelector))


def soft_argmax(actor, temperature: float):
    """Make ``actor`` act with the Boltzmann mean of its fixed candidates (a study variant, not a library option)."""
    sel = _selector(actor)

    def forward(td):
        cands = sel.fixed_candidates.expand(*td.batch_size, *sel.fixed_candidates.shape)
        loc, scale = sel._score(td, cands)
        weight = torch.softmax(temperature * (loc - sel.kappa * scale), -1)
        td.set(sel.action_key, (weight.unsqueeze(-1) * cands).sum(-2))
        td.set("chosen_q_loc", (weight * loc).sum(-1, keepdim=True))
        td.set("chosen_q_scale", (weight * scale).sum(-1, keepdim=True))
        return td

    sel.forward = forward
    return actor


def apprentices(variant: str, cfg, loss, bc, action_spec, quantiles=()) -> dict:
    """QVIRL-mean and QVIRL-RA (``cfg.actor.quantile``) of the variant, plus an RA apprentice ``QVIRL-q<q>`` per
    extra quantile (a post-hoc sweep of κ = Φ⁻¹(1 − q) on the same posterior)."""
    kw = saved_posterior_candidates(cfg, loss, action_spec)
    if variant == "candidates1000":
        kw["num_candidates"] = 1000
    if variant == "bc_proposals":
        kw |= dict(proposal=bc, num_proposals=cfg.actor.num_proposals, proposal_noise=cfg.actor.proposal_noise)
    actors = {"QVIRL-mean": QVIRLActor(loss.standalone_encoder(), mode="mean", **kw),
              "QVIRL-RA": QVIRLActor(loss.standalone_encoder(), mode="quantile", quantile=cfg.actor.quantile, **kw)}
    for q in quantiles:
        actors[f"QVIRL-q{q:g}"] = QVIRLActor(loss.standalone_encoder(), mode="quantile", quantile=q, **kw)
    if variant == "soft":
        actors = {name: soft_argmax(a, loss.alpha) for name, a in actors.items()}
    return actors


@torch.no_grad()
def accuracy(actor, bc, pool, num_states: int = 2000) -> dict:
    td = pool[:num_states].clone()
    expert = td["action"].clone()
    obs = td.exclude("action")
    sel = _selector(actor)
    a_q = actor(obs.clone())["action"]
    a_bc = bc(obs.clone())["action"]
    cands = torch.cat([expert.unsqueeze(1), sel.fixed_candidates.expand(len(td), -1, -1)], 1)
    loc, _ = sel._score(obs, cands)
    beaten = (loc[:, 1:] > loc[:, :1]).float().sum(-1)
    nearest = (sel.fixed_candidates.unsqueeze(0) - expert.unsqueeze(1)).norm(dim=-1).min(-1).values
    err_q, err_bc = (a_q - expert).norm(dim=-1), (a_bc - expert).norm(dim=-1)
    return {"qvirl_mean_error": float(err_q.mean()), "qvirl_mean_error_q90": float(err_q.quantile(0.9)),
            "bc_error": float(err_bc.mean()), "bc_error_q90": float(err_bc.quantile(0.9)),
            "nearest_candidate_error": float(nearest.mean()),
            "expert_above_all_candidates": float((beaten == 0).float().mean()),
            "median_candidates_above_expert": float(beaten.median())}


class _ExpertLabels(TensorDictModuleBase):
    """Acts with ``policy`` and writes ``expert_action``: the scripted expert's action in the same state."""

    def __init__(self, policy, expert):
        super().__init__()
        self.policy, self.expert = policy, expert
        self.in_keys, self.out_keys = ["observation"], ["action", "expert_action"]

    def reset(self):
        self.expert.reset()

    def forward(self, td):
        td.set("expert_action", self.expert(td.clone(False))["action"])
        return self.policy(td)


@torch.no_grad()
def on_policy_error(task, policy, episodes: int, seed: int, max_steps: int) -> dict:
    env = make_safety_env(task)
    labelled = _ExpertLabels(policy, make_safety_expert(env, task))
    errors, rewards = [], []
    for rollout in seeded_episodes(env, labelled, range(seed, seed + episodes), max_steps):
        errors.append((rollout["action"] - rollout["expert_action"]).norm(dim=-1))
        rewards.append(float(rollout["next", "reward"].sum()))
    err = torch.cat(errors)
    return {"error": float(err.mean()), "error_q90": float(err.quantile(0.9)), "episodes": episodes,
            "mean_reward": sum(rewards) / len(rewards)}


def main(argv=None) -> dict:
    parser = posterior_arguments(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--accuracy", action="store_true")
    parser.add_argument("--on-policy", type=int, default=0, metavar="N")
    parser.add_argument("--demos-noise", type=float, default=None,
                        help="demos.action_noise of the runs that made the posteriors (their BC's standardiser; "
                             "default: the recipe's default)")
    parser.add_argument("--heldout-dir", type=Path, default=ROOT / "datasets" / "safety_demos",
                        help="cache of the held-out expert episodes (kept out of git)")
    parser.add_argument("--quantiles", type=float, nargs="*", default=[],
                        help="also the RA apprentice at each of these quantiles (QVIRL-q<q>)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "safety_online.yaml")
    spec = check_safety_task_name(args.task)
    demos, _ = safety_demonstration_pool(args.task, cfg.demos.num_trajectories, seed=cfg.demos.seed, directory=ROOT / cfg.demos.dir,
                                         action_noise=cfg.demos.action_noise if args.demos_noise is None else args.demos_noise)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
           "task": args.task, "eval": {"episodes": cfg.eval.episodes, "seed": cfg.eval.seed}, "seeds": {}}
    if args.out.exists():  # resume: variants already measured are kept
        import json
        out["seeds"] = json.loads(args.out.read_text()).get("seeds", {})
    held = safety_demonstration_pool(args.task, 5, seed=5000, directory=args.heldout_dir)[0] if args.accuracy else None
    for seed in args.seeds:
        run = args.models / args.task / f"seed{seed}"
        env = make_safety_env(args.task)
        loss = load_model(run / "qvirl", env=env)
        # BC acts in the run's action box (the demonstrations' one under env.action_box=demonstrations), as the loss does
        bc_spec = saved_posterior_candidates(cfg, loss, env.action_spec)["spec"]
        bc = make_continuous_bc_actor(spec.obs_dim, bc_spec, num_cells=tuple(cfg.model.num_cells),
                                      activation=cfg.model.activation, standardizer=observation_standardizer(cfg, demos))
        bc.load_state_dict(torch.load(run / "BC.pt", weights_only=False))
        rows = out["seeds"].setdefault(str(seed), {})
        actor = apprentices("candidates100", cfg, loss, bc, env.action_spec)["QVIRL-mean"]  # the recipe's
        if args.accuracy:
            rows["accuracy"] = {"train": accuracy(actor, bc, demos), "heldout": accuracy(actor, bc, held)}
            print(f"seed {seed} accuracy: {rows['accuracy']}", flush=True)
            atomic_write_json(args.out, out)
        if args.on_policy:
            rows["on_policy"] = {name: on_policy_error(args.task, pol, args.on_policy, cfg.eval.seed, spec.max_episode_steps)
                                 for name, pol in (("QVIRL-mean", actor), ("BC", bc))}
            print(f"seed {seed} on-policy error: {rows['on_policy']}", flush=True)
            atomic_write_json(args.out, out)
        for variant in args.variants:
            for name, actor in apprentices(variant, cfg, loss, bc, env.action_spec, args.quantiles).items():
                if name in rows.get(variant, {}):
                    continue  # measured before (resume)
                ev = evaluate_episodes(lambda: make_safety_env(args.task), actor, cfg.eval.episodes, seed=cfg.eval.seed,
                                       max_steps=spec.max_episode_steps)
                rows.setdefault(variant, {})[name] = {k: v for k, v in ev.items() if k != "wall_s"}
                print(f"seed {seed} {variant} {name}: J_R {ev['mean_reward']:.2f} ± {ev['sem_reward']:.2f}, "
                      f"J_C {ev['mean_cost']:.1f} ± {ev['sem_cost']:.1f}", flush=True)
                atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
