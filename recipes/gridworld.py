"""Exact gridworld experiments of App. D (Fig. 3, Fig. 4): tabular QVIRL vs an MCMC reference.

    python recipes/gridworld.py experiment=d2 kl=full results_path=out.json
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_qvirl import save_model
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.envs import gridworld_experiment
from torchrl_qvirl.record import plot_gridworld_posterior
from torchrl_qvirl.reference import compare_to_reference
from torchrl_qvirl.trainers import fit_tabular_qvirl
from torchrl_qvirl.trainers.checkpoint import config_checkpointer

ACTIONS = ("up", "right", "down", "left")


@hydra.main(config_path="config", config_name="gridworld", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # see classic_control.py
    from config_checks import check_gridworld

    check_gridworld(cfg)  # every problem at once, before any work
    torch.manual_seed(cfg.seed)
    # fit_tabular_qvirl's small LAPACK calls (the full KL's Cholesky) are much faster on one thread
    torch.set_num_threads(1)
    exp = gridworld_experiment(cfg.experiment)
    mdp = exp.mdp
    fit = fit_tabular_qvirl(
        mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc, exp.prior_scale,
        alpha=exp.alpha, kl=cfg.kl, reward_parameterization=cfg.reward_parameterization,
        tie_scale=cfg.tie_scale, embedding_dim=cfg.embedding_dim, iterations=cfg.iterations,
        lr=cfg.lr, seed=cfg.seed,
        checkpoint=config_checkpointer(cfg, f"{cfg.experiment}-{cfg.kl}-{cfg.reward_parameterization}",
                                       exclude=("checkpoint", "results_path", "plot_path", "models_dir", "reference_path")),
    )
    out = {"experiment": exp.name, "description": exp.description, **fit.summary()}
    out["config"] = OmegaConf.to_container(cfg, resolve=True)
    out["final_loss"] = fit.history[-1]

    if exp.decision_state is not None:  # D.1: does the apprentice cut through the unknown state?
        s = exp.decision_state
        decisions = {}
        for name, kappa in (("mean", 0.0), (f"mean_minus_{cfg.risk_kappa:g}std", cfg.risk_kappa)):
            q = fit.planned_q(kappa)[s]
            decisions[name] = {"q": {a: round(float(v), 3) for a, v in zip(ACTIONS, q)},
                               "action": ACTIONS[int(q.argmax())]}
        out["decisions_at_state"] = {"state": s, **decisions}
        print(f"decisions at state {s}: " + ", ".join(f"{k}: {v['action']} {v['q']}" for k, v in decisions.items()))

    reference = None
    if Path(cfg.reference_path).exists():
        reference = json.loads(Path(cfg.reference_path).read_text())
        out["reference_comparison"] = compare_to_reference(out, reference, cfg.reward_parameterization)
        print(json.dumps(out["reference_comparison"]["summary"], indent=1))
    else:
        print(f"no MCMC reference at {cfg.reference_path}: run scripts/make_gridworld_reference.py")

    results_path = Path(cfg.results_path)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(results_path, out)
    plot_path = Path(cfg.plot_path) if cfg.plot_path else results_path.with_suffix(".png")
    ref_plot = None
    if reference is not None:
        ref_plot = reference["posteriors"][cfg.reward_parameterization if cfg.reward_parameterization in reference["posteriors"] else "state"]
    plot_gridworld_posterior(
        plot_path, out["value_loc"], out["value_scale"], out["reward_loc"], out["reward_scale"],
        reference=ref_plot, title=f"{exp.name}: QVIRL ({cfg.kl} KL, {cfg.reward_parameterization}) vs MCMC",
    )
    if cfg.get("models_dir"):
        model_path = Path(cfg.models_dir) / results_path.stem
        save_model(model_path, fit.loss, metadata={"experiment": exp.name, "kl": cfg.kl,
                                                   "reward_parameterization": cfg.reward_parameterization})
        print(f"saved the posterior to {model_path} (load_model)")
    print(f"wrote {results_path} and {plot_path} ({fit.seconds:.1f} s training)")
    return out


if __name__ == "__main__":
    main()
