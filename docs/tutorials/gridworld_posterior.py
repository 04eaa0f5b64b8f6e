"""
The gridworld posterior beside NUTS
===================================

Appendix D.2 of the paper: a slippery 3x3 gridworld whose nine rewards are all unknown, five expert runs
from the start state and a N(0, 66²) prior on every reward. With the dynamics known, QVIRL's KL (Eq. 10)
runs exactly over every state-action pair, and its Gaussian posterior over rewards can be set beside a
reference posterior that NUTS samples with value iteration inside the Boltzmann likelihood.

This tutorial

1. fits tabular QVIRL (:func:`torchrl_qvirl.trainers.fit_tabular_qvirl`),
2. sets it beside the NUTS reference kept in ``results/gridworld_reference_d2.json`` (4 chains of 1500
   samples, made by ``scripts/make_gridworld_reference.py``) with
   :func:`torchrl_qvirl.reference.compare_to_reference`,
3. samples a NUTS chain itself (:func:`torchrl_qvirl.reference.nuts_reward_posterior`) on the smaller
   appendix D.1 problem.

``python recipes/gridworld.py experiment=d2 kl=full`` is the full-size version (20 000 iterations).
"""

# %%
# The problem
# -----------
# :func:`~torchrl_qvirl.envs.gridworld_d2` returns the MDP (``transition [S, A, S]``, terminal mask, γ), the
# demonstrations as a TensorDict of transitions and the reward prior. States are numbered row by row from the
# top left; state 2 (top right) is the terminal goal and state 1 an obstacle.
import json
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from torchrl_qvirl.envs import gridworld_d2
from torchrl_qvirl.reference import compare_to_reference, nuts_reward_posterior, posterior_summary
from torchrl_qvirl.trainers import fit_tabular_qvirl

torch.manual_seed(0)
torch.set_num_threads(1)  # tiny [S, A] tensors: one thread is the fastest here

exp = gridworld_d2()
mdp = exp.mdp
print(exp.description)
print("transition", tuple(mdp.transition.shape), "demonstrated steps", exp.demonstrations.batch_size[0])
print("true reward per state", mdp.reward.tolist())

# %%
# Tabular QVIRL
# -------------
# ``fit_tabular_qvirl`` trains a :class:`~torchrl_qvirl.modules.TabularQPosterior` (μ_Q, σ_Q and an
# embedding per state-action pair) with :class:`~torchrl_qvirl.QVIRLLoss` by full-batch Adam with a cosine
# step-size decay. ``kl="full"`` is the joint Gaussian KL over all S·A rewards;
# ``reward_parameterization="state_action"`` gives every R(s, a) the prior of its state. The recipe runs
# 20 000 iterations at ``lr=0.1``; 2000 iterations at ``lr=1.0`` keep this fit to about half a minute.
fit = fit_tabular_qvirl(
    mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc, exp.prior_scale,
    alpha=exp.alpha, kl="full", reward_parameterization="state_action", iterations=2000, lr=1.0, seed=0,
)
qvirl = fit.summary()
root = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "results" / "gridworld_reference_d2.json").is_file())
full_run = json.loads((root / "results" / "gridworld_d2_full_state_action.json").read_text())
print(f"{fit.seconds:.1f} s; last record: {fit.history[-1]}")
for s in range(9):
    print(f"state {s}: R = {qvirl['reward_loc'][s]:7.1f} ± {qvirl['reward_scale'][s]:5.1f}   "
          f"(the recipe's 20k iterations: {full_run['reward_loc'][s]:7.1f} ± {full_run['reward_scale'][s]:5.1f})")

# %%
# The apprentices plan on the reward posterior: value iteration on μ_R (the mean plan) or on μ_R − 2σ_R
# (a risk-averse plan), :meth:`~torchrl_qvirl.trainers.TabularFit.planned_q`.
actions = ("up", "right", "down", "left")
for kappa in (0.0, 2.0):
    plan = fit.planned_q(kappa).argmax(-1)
    print(f"kappa={kappa}: " + ", ".join(f"{s}:{actions[a]}" for s, a in enumerate(plan.tolist()) if s != 2))

# %%
# QVIRL beside the NUTS reference
# -------------------------------
# The state-action reference in ``results/gridworld_reference_d2.json`` is the posterior of the same model
# as the QVIRL fit above, with the exact Boltzmann likelihood in place of Eq. 9's approximation.
# ``compare_to_reference`` scores the QVIRL summary against it per state: the error of the mean in
# reference standard deviations and the log ratio of the standard deviations.
reference = json.loads((root / "results" / "gridworld_reference_d2.json").read_text())
comparison = compare_to_reference(qvirl, reference, "state_action")
for name, scores in comparison["summary"].items():
    print(name, {k: round(v, 3) for k, v in scores.items()})

ref = reference["posteriors"]["state_action"]
states = torch.arange(9)
fig, ax = plt.subplots(figsize=(7, 3.2))
ax.errorbar(states - 0.12, ref["reward_loc"], yerr=ref["reward_scale"], fmt="o", capsize=3, label="NUTS reference")
ax.errorbar(states + 0.12, qvirl["reward_loc"], yerr=qvirl["reward_scale"], fmt="s", capsize=3, label="QVIRL")
ax.plot(states, mdp.reward, "k_", markersize=14, label="true reward")
ax.set_xticks(states.tolist())
ax.set_xlabel("state")
ax.set_ylabel("R(s, a*(s)): mean ± std")
ax.legend(fontsize=8)
fig.tight_layout()

# %%
# Sampling a reference
# --------------------
# :func:`~torchrl_qvirl.reference.nuts_reward_posterior` samples the Bayesian IRL posterior over rewards
# with Pyro's NUTS; every step solves the MDP exactly (policy iteration with an implicit gradient). The
# D.2 reference above took 26 min (state rewards) and 87 min (state-action rewards) of chain time, so here
# a chain on appendix D.1 instead: a deterministic gridworld in which only R(5) is unknown, whose exact
# posterior (by 1-D integration, :func:`~torchrl_qvirl.envs.gridworld_d1`) has mean −10.0 and std 6.0.
from torchrl_qvirl.envs import gridworld_d1  # noqa: E402

d1 = gridworld_d1()
chain = nuts_reward_posterior(
    d1.mdp.transition, d1.mdp.terminal, d1.mdp.gamma, d1.states, d1.actions, d1.prior_loc, d1.prior_scale,
    alpha=d1.alpha, reward_parameterization="state", num_samples=200, warmup_steps=200, seed=0,
)
summary = posterior_summary(chain)
print(f"{chain['runtime_s']:.1f} s, R-hat max {float(chain['r_hat'].max()):.3f}, divergences {chain['divergences']}")
print(f"R(5): {summary['reward_loc'][5]:.1f} ± {summary['reward_scale'][5]:.1f} (exact: -10.0 ± 6.0)")

# %%
# The full-length fits (``python recipes/gridworld.py experiment=d2 kl=full``, ``experiment=d1``) write the
# comparison into their JSON's ``reference_comparison`` and a Fig. 4-like plot
# (:func:`~torchrl_qvirl.record.plot_gridworld_posterior`) of the value and reward posteriors over the
# reference histograms.
