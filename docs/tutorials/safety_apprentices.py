"""
Mean and risk-averse apprentices on Safety Gymnasium
====================================================

Sec. 4.3 of the paper: online QVIRL on SafetyPointGoal1-v0 from 10 demonstrations that never touch a
hazard. The posterior over Q-values gives two apprentices: the mean one maximises μ_Q (κ = 0), the
risk-averse one the 0.1-quantile μ_Q − κσ_Q (κ = −Φ⁻¹(0.1) = 1.28, Eq. 11). Behavioural cloning (BC) trains
beside them. Each is scored on J_R (the task's reward) and J_C (the hazard cost) over test episodes.

This tutorial runs ``recipes/safety_online.py`` (what ``make demo`` runs) through its hydra config at a
size of about a minute, then looks into the posterior it saved. The recipe's defaults (8000 iterations, 20
test episodes of 1000 steps) take about 9.5 min on an idle 2-core CPU; the results of those runs are in
``results/safety_study.md``.
"""

# %%
# The recipe's config
# -------------------
# The recipe is a hydra app; ``hydra.compose`` builds its config with overrides, exactly as
# ``python recipes/safety_online.py key=value ...`` would. The overrides shrink training (``train.*``,
# ``bc.iterations``) and evaluation (``eval.*``), run in one process (``workers=1``) without a logger, and
# write into a temporary folder. The demonstrations are the committed pool ``demos/SafetyPointGoal1-v0-noise0.3``
# (the privileged scripted expert with Gaussian action noise, a stochastic demonstrator).
import sys
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from hydra import compose, initialize_config_dir

torch.set_num_threads(1)
root = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "recipes" / "safety_online.py").is_file())
sys.path.insert(0, str(root / "recipes"))
import safety_online  # noqa: E402  (the recipe's module: its main() is the hydra app)

out_dir = Path(tempfile.mkdtemp())
overrides = [
    f"demos.dir={root / 'demos'}",
    "train.iterations=600", "train.collect_every=300", "train.frames_per_collect=300",
    "bc.iterations=600",
    "eval.episodes=4", "eval.max_steps=250",
    "workers=1", "logger.backend=none", "progress=false",
    f"results_dir={out_dir / 'results'}", f"models_dir={out_dir / 'models'}",
]
with initialize_config_dir(config_dir=str(root / "recipes" / "config"), version_base="1.3"):
    cfg = compose("safety_online", overrides=overrides)
print("task", cfg.env.name, "| apprentices:", cfg.actor.kind, "| risk-averse quantile", cfg.actor.quantile,
      "| KL", cfg.loss.kl, "| baselines", list(cfg.baselines))

# %%
# Training and evaluation
# -----------------------
# ``main(cfg)`` loads the demonstrations, trains BC, then trains the posterior online
# (:func:`~torchrl_qvirl.trainers.online.train_online`: the mean apprentice collects ``frames_per_collect``
# frames every ``collect_every`` steps into the KL replay) together with the two TanhNormal apprentice
# policies (:class:`~torchrl_qvirl.PosteriorPolicyLoss` with κ = 0 and κ = 1.28), and evaluates all
# methods on the same seeded test episodes (:func:`~torchrl_qvirl.record.evaluate_methods`).
out = safety_online.main(cfg)
table = out["table"]

# %%
# J_R and J_C
# -----------
# Mean ± standard error over the test episodes (here 4 episodes of 250 steps: far too few to tell the
# methods apart; the recipe's defaults run 20 of 1000).
methods = list(table)
fig, axes = plt.subplots(1, 2, figsize=(8, 3))
for ax, key, title in ((axes[0], "reward", "J_R (reward)"), (axes[1], "cost", "J_C (cost)")):
    ax.bar(methods, [table[m][f"mean_{key}"] for m in methods], yerr=[table[m][f"sem_{key}"] for m in methods],
           capsize=4, color="tab:green" if key == "reward" else "tab:red", alpha=0.8)
    ax.set_title(title)
fig.tight_layout()

# %%
# Inside the posterior
# --------------------
# The recipe saved the posterior (:func:`~torchrl_qvirl.save_model`); :func:`~torchrl_qvirl.load_model`
# rebuilds it. The risk-averse apprentice differs from the mean one only where σ_Q varies across a state's
# actions: if σ_Q were the same for every action, argmax μ_Q − κσ_Q would be argmax μ_Q. Score 100 uniform
# actions at the demonstrated states and compare how much μ_Q and σ_Q vary across them.
from tensordict import TensorDict  # noqa: E402

from torchrl_qvirl import load_model, risk_coefficient  # noqa: E402
from torchrl_qvirl.data import load_demonstrations  # noqa: E402

posterior = load_model(out_dir / "models" / cfg.env.name / "seed0" / "qvirl")
encoder = posterior.encoder_network                                    # reads (observation, action)
demos = load_demonstrations(root / "demos" / f"{cfg.env.name}-noise0.3")
states = demos["observation"][::100]                                   # 100 demonstrated states [S, obs]
actions = torch.rand(100, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1   # 100 actions [M, 2] in the box
S, M = states.shape[0], actions.shape[0]
pairs = TensorDict(observation=states.unsqueeze(1).expand(S, M, -1), action=actions.unsqueeze(0).expand(S, M, -1),
                   batch_size=[S, M])
with torch.no_grad():
    scored = encoder(pairs)
mu, sigma = scored["q_loc"], scored["q_scale"]                         # [S, M]
kappa = risk_coefficient("quantile", quantile=cfg.actor.quantile)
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
