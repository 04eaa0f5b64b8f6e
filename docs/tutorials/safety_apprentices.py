"""
Mean and risk-averse apprentices on Safety Gymnasium
====================================================

Sec. 4.3 of the paper: online QVIRL on SafetyPointGoal1-v0 from 10 demonstrations that never touch a
hazard. The posterior over Q-values gives two apprentices: the mean one maximises μ_Q (κ = 0), the
risk-averse one the 0.1-quantile μ_Q − κσ_Q (κ = −Φ⁻¹(0.1) = 1.28, Eq. 11). Behavioural cloning (BC) trains
beside them. Each is scored on J_R (the task's reward) and J_C (the hazard cost) over test episodes.

This tutorial builds the components of ``recipes/safety_online.py`` (what ``make demo`` runs) from the
library's API, at a size of about a minute: networks of 2x64 units (the recipe's: 2x128), 400 Adam steps
with two collections of 300 frames, 4 test episodes of 250 steps. The recipe's defaults (8000 steps, 20 test
episodes of 1000 steps) take about 9.5 min on an idle 2-core CPU; the results of those runs are in ``results/safety_study.md``.
"""

# %%
# The demonstrations and the task
# -------------------------------
# The committed pool ``demos/SafetyPointGoal1-v0-noise0.3``: 10 trajectories of 1000 steps of the
# privileged scripted expert with Gaussian action noise (a stochastic demonstrator), none of them with a
# hazard cost. :func:`~torchrl_qvirl.data.load_demonstrations` checks every file against its digest.
# :func:`~torchrl_qvirl.envs.safety.make_safety_env` gives the task as a TorchRL env with the
# ``("next", "cost")`` entry beside the reward.
from functools import partial
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDict

from torchrl_qvirl import (ContrastActions, InputStandardizer, PosteriorPolicyLoss, QVIRLEncoder, QVIRLLoss, make_posterior_policy,
                           risk_coefficient)
from torchrl_qvirl.data import QVIRLReplay, load_demonstrations, trajectory_ids
from torchrl_qvirl.envs.safety import make_safety_env
from torchrl_qvirl.modules.baselines import make_continuous_bc_actor
from torchrl_qvirl.objectives import BCLoss
from torchrl_qvirl.record import evaluate_methods
from torchrl_qvirl.trainers.online import OnlineConfig, train_online

torch.manual_seed(0)
torch.set_num_threads(1)
TASK = "SafetyPointGoal1-v0"
root = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "demos" / f"{TASK}-noise0.3").is_dir())
demos = load_demonstrations(root / "demos" / f"{TASK}-noise0.3")
env = make_safety_env(TASK)
obs_dim, action_spec = env.observation_spec["observation"].shape[-1], env.action_spec
print(f"{trajectory_ids(demos).numel()} demonstrations, {demos.batch_size[0]} transitions, "
      f"summed cost {demos['next', 'cost'].sum():.0f}; observation [{obs_dim}], action {list(action_spec.shape)} "
      f"in [{action_spec.space.low.min():.0f}, {action_spec.space.high.max():.0f}]")

# %%
# The posterior and the two apprentices
# -------------------------------------
# The encoder scores (s, a) pairs (:meth:`~torchrl_qvirl.QVIRLEncoder.mlp` with ``num_actions=None``),
# on observations standardised with the demonstrations' statistics. Each apprentice is a TanhNormal policy
# (:func:`~torchrl_qvirl.make_posterior_policy`) trained by a :class:`~torchrl_qvirl.PosteriorPolicyLoss`
# on E_π[μ_Q − κσ_Q] plus an entropy term: κ = 0 for the mean apprentice, κ = 1.28 for the 0.1-quantile
# one (:func:`~torchrl_qvirl.risk_coefficient`). The mean apprentice also proposes the next-state action
# of the loss's inverse Bellman map.
#
# The expert's first action coordinate is often exactly on the box's face (the env clips actions), where
# a uniform draw never lands; the loss's contrast actions are put on a face with the demonstrations' share
# of face actions, per coordinate (``contrast_boundary_prob`` of the loss's
# :class:`~torchrl_qvirl.objectives.ContrastActions`, its sampled action sets of App. B.3).
standardizer = InputStandardizer.from_data(demos["observation"])
encoder = QVIRLEncoder.mlp(obs_dim, None, action_dim=action_spec.shape[-1], num_cells=(64, 64),
                           activation="relu", standardizer=standardizer)
kappas = {"QVIRL-mean": 0.0, "QVIRL-RA": risk_coefficient("quantile", quantile=0.1)}
policies = {name: make_posterior_policy(obs_dim, action_spec, num_cells=(64, 64), standardizer=standardizer)
            for name in kappas}
policy_losses = {name: PosteriorPolicyLoss(policies[name], encoder, kappa=kappa) for name, kappa in kappas.items()}
on_face = (demos["action"].abs() - 1.0).abs() <= 1e-6
face_share = on_face.float().mean(0)
print("κ:", {name: round(kappa, 3) for name, kappa in kappas.items()}, "| share of face actions:",
      [round(share, 3) for share in face_share.tolist()])
contrast = ContrastActions(action_spec=action_spec, num_contrast_actions=100, proposal=policies["QVIRL-mean"],
                           num_next_candidates=100, contrast_boundary_prob=face_share)
loss = QVIRLLoss(encoder, alpha=1.0, gamma=0.99, prior_loc=0.0, prior_scale=1.0, num_expert=demos.batch_size[0],
                 kl="full", contrast=contrast)

# %%
# Online training
# ---------------
# :class:`~torchrl_qvirl.data.QVIRLReplay` holds the demonstrations and the apprentice's own transitions;
# each sample is ``TensorDict(expert=[64], kl=[64])``, the KL half from each source.
# :func:`~torchrl_qvirl.trainers.online.train_online` alternates ``collect_every`` Adam steps on the
# posterior and both apprentice losses (one backward, one optimiser) with a collection of
# ``frames_per_collect`` frames by the perturbed mean apprentice into the replay.
replay = QVIRLReplay(demos, online_capacity=10_000, batch_size=64, kl_batch_size=64,
                     proportions={"expert": 0.5, "online": 0.5}, seed=0)
run = OnlineConfig(iterations=400, collect_every=200, frames_per_collect=300, log_every=25, seed=0)
stats = train_online(loss, replay, partial(make_safety_env, TASK), policies["QVIRL-mean"], run, progress=False,
                     policy_losses=policy_losses, action_spec=action_spec)
print(f"{run.iterations} steps, {stats['online_frames']} online frames in {stats['seconds']:.0f} s")

# %%
# BC, the imitation baseline, is TorchRL's ``BCLoss`` on a deterministic actor, trained on the
# demonstrations alone for as many steps.
bc = make_continuous_bc_actor(obs_dim, action_spec, num_cells=(64, 64), standardizer=standardizer)
bc_loss = BCLoss(bc, loss_function="l2")
optim = torch.optim.Adam(bc_loss.parameters(), lr=1e-3, weight_decay=1e-3)
for _ in range(run.iterations):
    out = bc_loss(replay.expert.sample(64))
    optim.zero_grad()
    out["loss_bc"].backward()
    optim.step()

# %%
# J_R and J_C
# -----------
# :func:`~torchrl_qvirl.record.evaluate_methods` plays every apprentice on the same seeded test episodes
# (seeds disjoint from the demonstrations'), summing reward and cost per episode. Here 4 episodes of 250
# steps: far too few, after far too little training, to tell the methods apart; the recipe's defaults run
# 20 of 1000.
apprentices = {**policies, "BC": bc}
evaluations = evaluate_methods(partial(make_safety_env, TASK), apprentices, 4, seed=100_000, max_steps=250)
for name, ev in evaluations.items():
    print(f"{name:11s} J_R {ev['mean_reward']:6.2f} ± {ev['sem_reward']:.2f}   J_C {ev['mean_cost']:6.1f} ± "
          f"{ev['sem_cost']:.1f}")

methods = list(evaluations)
fig, axes = plt.subplots(1, 3, figsize=(11, 3))
for ax, key, title, color in ((axes[0], "reward", "J_R (reward)", "tab:green"), (axes[1], "cost", "J_C (cost)", "tab:red")):
    ax.bar(methods, [evaluations[m][f"mean_{key}"] for m in methods],
           yerr=[evaluations[m][f"sem_{key}"] for m in methods], capsize=4, color=color, alpha=0.8)
    ax.set_title(title)
rows = [row for row in stats["history"] if "loss_likelihood" in row]
axes[2].plot([row["iteration"] for row in rows], [row["loss_likelihood"] for row in rows])
axes[2].set_xlabel("Adam step")
axes[2].set_title("QVIRL loss_likelihood (−log p(a|s))")
fig.tight_layout()

# %%
# Inside the posterior
# --------------------
# The risk-averse apprentice differs from the mean one only where σ_Q varies across a state's actions: if
# σ_Q were the same for every action, argmax μ_Q − κσ_Q would be argmax μ_Q. Score 100 uniform actions at
# 100 demonstrated states and compare how much μ_Q and σ_Q vary across them.
states = demos["observation"][::100]                                   # 100 demonstrated states [S, obs]
actions = torch.rand(100, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1   # 100 actions [M, 2] in the box
S, M = states.shape[0], actions.shape[0]
pairs = TensorDict(observation=states.unsqueeze(1).expand(S, M, -1), action=actions.unsqueeze(0).expand(S, M, -1),
                   batch_size=[S, M])
with torch.no_grad():
    scored = encoder(pairs)
mu, sigma = scored["q_loc"], scored["q_scale"]                         # [S, M]
kappa = kappas["QVIRL-RA"]
same = (mu.argmax(1) == (mu - kappa * sigma).argmax(1)).float().mean()
print(f"std across a state's actions: mu_Q {mu.std(1).mean():.3f}, sigma_Q {sigma.std(1).mean():.3f}")
print(f"kappa = {kappa:.3f}; the mean and the risk-averse argmax agree at {same:.0%} of the states")

fig, ax = plt.subplots(figsize=(4.5, 3.2))
ax.scatter(mu[0], sigma[0], s=10)
ax.set_xlabel("μ_Q(s, a)")
ax.set_ylabel("σ_Q(s, a)")
ax.set_title("100 actions at one demonstrated state", fontsize=9)
fig.tight_layout()

# %%
# Where σ_Q barely varies across a state's actions, the two apprentices act alike, which is what the
# full-size runs measured: on SafetyPointGoal1 and SafetyCarGoal1 σ_Q varies across a state's actions by
# about 2 % of μ_Q's spread, and the risk-averse apprentice's cost is not markedly lower than the mean
# one's (``results/safety_study.md``). ``recipes/safety_reward_sac.py`` tries risk-aversion by planning
# instead: TorchRL's SAC on the reward posterior's μ_R − κσ_R.
