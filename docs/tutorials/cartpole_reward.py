"""
CartPole from one trajectory, then DQN on the learned reward
============================================================

QVIRL learns a posterior over Q-values from a single expert trajectory of CartPole-v1 (Sec. 4.1 of the
paper). Two things come out of it:

* an apprentice that acts on the posterior (:class:`~torchrl_qvirl.QVIRLActor`, argmax μ_Q − κσ_Q), and
* a reward: Lemma 1 turns the Q posterior into a posterior over R(s, a), which
  :class:`~torchrl_qvirl.envs.QVIRLReward` writes into an env as a TorchRL transform, so that any TorchRL
  agent can train on it without seeing the true reward.

This tutorial does both at a small size, then trains TorchRL's DQN (:func:`torchrl_qvirl.trainers.dqn.train_dqn`)
on the learned reward and scores the agent on the true one. ``python recipes/reward_transfer.py`` is the
full-size version (3 demonstrations, 10 000 QVIRL iterations, 100 000 DQN frames, 3 seeds).
"""

# %%
# One expert trajectory
# ---------------------
# The demonstration pools under ``demos/`` were made by ``recipes/make_demos.py`` from the DQN experts in
# ``experts/``. :func:`~torchrl_qvirl.data.load_demonstrations` validates a pool against the env's specs;
# :func:`~torchrl_qvirl.data.sample_trajectories` draws whole trajectories from it (seeded).
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from torchrl_qvirl import QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay, load_demonstrations, sample_trajectories
from torchrl_qvirl.envs import QVIRLReward, make_classic_env
from torchrl_qvirl.experts.classic import evaluate_policy
from torchrl_qvirl.trainers.dqn import DQNConfig, train_dqn

torch.manual_seed(0)
torch.set_num_threads(1)
root = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "demos" / "CartPole-v1").is_dir())

env = make_classic_env("CartPole-v1")
pool = load_demonstrations(root / "demos" / "CartPole-v1", observation_spec=env.observation_spec["observation"],
                           action_spec=env.action_spec)
demos = sample_trajectories(pool, 1, seed=0)
print(f"pool: {pool.batch_size[0]} transitions; one trajectory: {demos.batch_size[0]} transitions")

# %%
# The posterior
# -------------
# The encoder writes μ_Q, σ_Q and a kernel embedding for every action; the loss is the negative ELBO of
# Eq. 4 divided by the number of demonstrated transitions (``num_expert``). In this strictly-batch setting
# (App. B.1) the replay samples the expert rows and the loss runs the reward KL over them too.
encoder = QVIRLEncoder.mlp(obs_dim=4, num_actions=2)
loss = QVIRLLoss(encoder, gamma=0.99, num_expert=demos.shape[0])
replay = QVIRLReplay(demos, batch_size=64, seed=0)
optim = torch.optim.Adam(loss.parameters(), lr=1e-3, weight_decay=1e-3)
curve = []
for step in range(2000):
    out = loss(replay.sample())
    optim.zero_grad()
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    optim.step()
    curve.append((out["loss_likelihood"] + out["loss_kl"]).item())

fig, ax = plt.subplots(figsize=(6, 2.8))
ax.plot(torch.tensor(curve).view(-1, 50).mean(-1))
ax.set_xlabel("iteration / 50")
ax.set_ylabel("-ELBO / N_E")
fig.tight_layout()

# %%
# The apprentice
# --------------
# ``mode="lcb"`` with κ = 1 acts on μ_Q − σ_Q (Eq. 11). :func:`~torchrl_qvirl.experts.classic.evaluate_policy`
# runs seeded greedy episodes; CartPole-v1's episodes end at 500 steps, the expert's return.
actor = QVIRLActor(encoder, mode="lcb", kappa=1.0, spec=env.action_spec)
apprentice = evaluate_policy("CartPole-v1", actor, num_episodes=10, seed=1000)
print(f"apprentice return: {apprentice['mean_reward']:.1f} ± {apprentice['std_reward']:.1f}")

# %%
# The learned reward
# ------------------
# ``QVIRLReward(loss)`` computes μ_R(s, a) = μ_Q(s, a) − γ μ_Q(s′, â′) for every transition and, with
# ``out_key="reward"`` (the default), replaces the env's reward with it. The true reward of CartPole is
# +1 at every step; the learned one varies with how expert-like a transition is.
learned = make_classic_env("CartPole-v1", reward_transform=QVIRLReward(loss, mode="mean"))
rollout = learned.rollout(8, actor)
print("learned reward of 8 apprentice steps:", [round(r, 3) for r in rollout["next", "reward"].squeeze(-1).tolist()])

# %%
# DQN on the learned reward
# -------------------------
# :func:`~torchrl_qvirl.trainers.dqn.train_dqn` runs TorchRL's ``DQNLoss`` with a collector over 16
# vectorised envs whose reward is replaced by ``reward_transform``. It keeps the weights with the best
# ``score``; as in the recipe, the score is the discounted return under the *learned* reward, so the true
# reward is never seen during training or selection. With γ equal to the loss's, μ_Q's greedy policy is
# optimal for μ_R in a deterministic env, so DQN can recover the apprentice's behaviour from the reward alone.
#
# Here DQN trains for 15 000 frames with a quarter update per frame.
cfg = DQNConfig(total_frames=15_000, init_random_frames=1_024, annealing_frames=6_000, eval_interval_frames=5_000,
                updates_per_frame=0.25, gamma=0.99)
scorer = QVIRLReward(loss, mode="mean")


def learned_return(policy):
    return evaluate_policy("CartPole-v1", policy, num_episodes=3, seed=3000, reward_transform=scorer,
                           gamma=cfg.gamma)["mean_reward"]


apprentice_learned = learned_return(QVIRLActor(encoder, spec=env.action_spec))
print(f"the mean apprentice's discounted learned return: {apprentice_learned:.3f}")
agent, run = train_dqn("CartPole-v1", cfg, learned_return, seed=0,
                       reward_transform=QVIRLReward(loss, mode="mean"), progress=False)
true = evaluate_policy("CartPole-v1", agent, num_episodes=10, seed=2000)
for row in run["history"]:
    print(f"{row['frames']:6d} frames: learned return {row['score']:.3f}")
print(f"selected at {run['selected_at_frames']} frames")
print(f"DQN's true return: {true['mean_reward']:.1f} ± {true['std_reward']:.1f} (the expert: 500)")

# %%
# ``python recipes/reward_transfer.py`` trains for 100 000 frames on 3 seeds; its agents reach
# 483.8 ± 11.4 on CartPole-v1 and −87.1 ± 3.1 on Acrobot-v1 (``results/reward_transfer.md``). The recipe
# keeps each posterior with :func:`~torchrl_qvirl.save_model`; the learned reward is rebuilt from the
# directory with ``QVIRLReward(load_model(path, env=env))``.
