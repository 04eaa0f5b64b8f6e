# Offline imitation on MuJoCo with unlabelled data (Sec. 4.2, Table 1; the protocol of Lyu et al. 2024):
# one expert trajectory is the demonstration, a D4RL-style dataset (medium / medium-replay /
# medium-expert, made here: D4RL cannot be downloaded) the unlabelled transitions of the KL term.
# QVIRL with the paper's settings (App. C) and BC on the same trajectory; normalised scores.
#   python recipes/mujoco_offline.py tasks=[Hopper-v4] datasets=[medium] seeds=1 qvirl.iterations=20000
defaults:
  - _self_
  - override hydra/job_logging: stdout

tasks: [Hopper-v4, HalfCheetah-v4, Walker2d-v4]
datasets: [medium, medium-replay, medium-expert]
seeds: 3                       # demonstration draws and network seeds
num_expert_trajectories: 1
expert_dir: demos              # expert pools <expert_dir>/<task> (recipes/make_demos.py from the SAC experts)
dataset_dir: datasets          # unlabelled pools <dataset_dir>/<task>-<dataset> (kept out of git)
qvirl:                         # App. C: MLP 2x128 ReLU, embedding 4, Adam 1e-3, weight decay 1e-3, batch 64
  iterations: 200000
  batch_size: 64
  kl_batch_size: 64
  expert_kl_proportion: 0.1    # share of the KL rows drawn from the demonstration (the rest: unlabelled)
  lr: 1.0e-3
  weight_decay: 1.0e-3
  num_cells: [128, 128]
  activation: relu
  embedding_dim: 4
  alpha: 1.0
  gamma: 0.99
  prior_scale: 1.0             # reward prior N(0, 1)
  num_contrast_actions: 100
  num_proposed_contrast: null  # actor.propose: this many of the Eq. 9 contrast actions sampled from the mean policy (null: none)
  kl_size_factor: null         # lambda: the KL weighs as lambda * N_E transitions (an expectation over the KL set) | null: its sum over every KL transition (ELBO, App. B.2)
actor:                         # QVIRL's apprentice
  mode: mean                   # Eq. 11's score mu_Q - kappa sigma_Q: mean (kappa 0) | lcb (actor.kappa) | quantile / cvar (of actor.quantile)
  kappa: null
  quantile: 0.1
  kind: candidates             # candidates: argmax of mu_Q over num_candidates uniform actions (the paper) | policy: a TanhNormal policy trained on the frozen posterior (max E[mu_Q] + entropy)
  num_candidates: 100
  num_proposals: 0             # kind=policy: act by the score over candidates, this many around the policy's action (App. B.3) | 0: the policy's action
  proposal_noise: 0.1          # std of those candidates' perturbations, in half-widths of the action box
  iterations: 20000            # kind=policy: Adam steps of the policy
  lr: 3.0e-4
  alpha_init: 0.1              # kind=policy: entropy coefficient (SAC-tuned to -act_dim entropy unless fixed_alpha)
  fixed_alpha: false
  propose: false               # kind=policy: train the policy with the posterior; it proposes Eq. 6's next-state action and qvirl.num_proposed_contrast contrasts (App. B.3) | false: trained after, on the frozen posterior
bc:
  iterations: 20000
  lr: 1.0e-3
eval:
  episodes: 10                 # final evaluation episodes per seed
  seed: 200000
threads: 1
progress: true
models_dir: outputs/mujoco_offline/models
results_path: outputs/mujoco_offline/mujoco_offline.json
table_path: outputs/mujoco_offline/mujoco_table.md
checkpoint:
  dir: null                    # DIR: each (task, dataset, seed, method) checkpoints under DIR; the same command resumes
  every: 10000
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
