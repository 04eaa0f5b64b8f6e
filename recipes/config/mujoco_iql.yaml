# Offline imitation on MuJoCo by reward relabelling (Sec. 4.2, Table 1, with the protocol of Lyu et al. 2024,
# SEABO): each reward model labels the dataset's transitions and TorchRL's IQL learns the policy offline.
# One command per (task, dataset):
#   python recipes/mujoco_iql.py task=Hopper-v4 dataset=medium 'seeds=[0,1,2]'
defaults:
  - _self_
  - override hydra/job_logging: stdout

task: Hopper-v4
dataset: medium                # medium | medium-replay | medium-expert (<dataset_dir>/<task>-<dataset>, recipes/make_demos.py)
seeds: [0]                     # each seed: the QVIRL posterior's, IQL's networks' and batches' (and the expert draw's)
# the labellings IQL learns from, one IQL member each (per seed), all trained as one vmapped step:
#   qvirl_mean: QVIRL's mu_R (Lemma 1)   qvirl_lcb: mu_R - kappa sigma_R (kappa: the lcb_quantile's normal quantile)
#   seabo: SEABO's search-based reward   true_reward: the dataset's own reward (the offline-RL ceiling)   constant: 1 everywhere
rewards: [qvirl_mean, qvirl_lcb, seabo, true_reward, constant]
demonstration: dataset_top     # dataset_top: the dataset's highest-return trajectory (SEABO) | expert_pool: one trajectory of <expert_dir>/<task>, drawn per seed
num_expert_trajectories: 1
expert_dir: demos
dataset_dir: datasets
labels_dir: datasets/labels    # <labels_dir>/<task>-<dataset>/<demonstration>/<reward>[-seed<k>].{pt,json}: made once, reused
lcb_quantile: 0.1              # qvirl_lcb's kappa = -Phi^-1(0.1) = 1.28, the paper's 0.1-quantile apprentice
scale_learned_rewards: true    # qvirl_* and true_reward: x 1000 / (max - min trajectory return) (IQL's rule); seabo and constant as they are
seabo:                         # alpha exp(-beta d / |A|), per "<task>-<dataset>" (SEABO's settings), else default
  default: {alpha: 1.0, beta: 0.5}
  Hopper-v4-medium-replay: {alpha: 1.0, beta: 1.0}
  Hopper-v4-medium-expert: {alpha: 10.0, beta: 0.1}
qvirl:                         # the posterior: App. C's settings (as recipes/config/mujoco_offline.yaml)
  iterations: 20000
  batch_size: 64
  kl_batch_size: 64
  expert_kl_proportion: 0.1
  lr: 1.0e-3
  weight_decay: 1.0e-3
  num_cells: [128, 128]
  activation: relu
  embedding_dim: 4
  alpha: 1.0
  gamma: 0.99
  prior_scale: 1.0
  num_contrast_actions: 100
  num_proposed_contrast: null
  kl_size_factor: null
iql:                           # SEABO's / IQL's D4RL locomotion settings
  train: true                  # false: the demonstrations, the labellings with their reward-recovery figures, and BC only
  iterations: 200000
  batch_size: 256
  lr: 3.0e-4
  num_cells: [256, 256]
  gamma: 0.99
  tau: 0.005
  temperature: 3.0
  expectile: 0.7
  cosine_actor_lr: true
  standardize_observations: false   # true: the dataset's observation mean/std in front of every network (SEABO: raw)
  compile: false
bc:                            # BC on the demonstration (TorchRL's BCLoss), the imitation baseline
  iterations: 20000
  lr: 1.0e-3
eval:
  episodes: 10                 # deterministic test episodes per member, the same for every member
  every: 50000                 # IQL steps between evaluations (and after the last)
  seed: 200000
threads: 1
progress: true
models_dir: outputs/mujoco_iql/models
results_dir: outputs/mujoco_iql    # <results_dir>/<task>-<dataset>.json; commit a result by copying it to results/
checkpoint:
  dir: null                    # DIR: the posteriors, BC and the IQL members checkpoint under DIR; the same command resumes
  every: 5000
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
