# SAC on QVIRL's reward posterior (App. D.1's risk-aversion by planning on the reward posterior):
# the posteriors that recipes/safety_online.py saved (models_dir/<task>/seed<k>/qvirl) replace the
# task's reward by mu_R (SAC-mean) or mu_R - kappa sigma_R (SAC-RA, Lemma 1 on every transition:
# torchrl_qvirl.envs.QVIRLReward); TorchRL's SAC trains on it online, its weights are selected by the
# LEARNED return only, and J_R / J_C (the task's true reward and cost) are measured on the main job's
# 20 test episodes.
#   python recipes/safety_reward_sac.py                                          # posteriors 0-2 (the members of the main job's seeds 0, 1)
#   python recipes/safety_reward_sac.py seeds=[0] sac.total_frames=20000 posteriors_dir=models/safety_rerun
defaults:
  - _self_
  - override hydra/job_logging: stdout

env:
  name: SafetyPointGoal1-v0
  action_box: posterior                # posterior: SAC acts in the box the posterior's reward was learned in (safety_online's env.action_box: SafetyCarGoal1's demonstrations span |a| <= 0.04) | env: the env's box
posteriors_dir: outputs/safety_online/models   # recipes/safety_online.py's models_dir
seeds: [0, 1, 2]                       # posterior seeds; seed k also seeds its SAC agents
agents:                                # name: kappa of the reward mu_R - kappa sigma_R (0: the posterior mean)
  SAC-mean: 0.0
  SAC-RA: 1.2816                       # the 0.1-quantile, as QVIRL-RA
sac:                                   # torchrl_qvirl.trainers.sac.SACConfig
  total_frames: 50000
  frames_per_batch: 1000
  init_random_frames: 5000
  utd_ratio: 1.0
  lr: 3.0e-4
  batch_size: 256
  buffer_size: 1000000
  gamma: 0.99                          # the posterior's gamma: mu_Q's greedy policy is optimal for mu_R at it
  tau: 0.005
  num_cells: [256, 256]
  eval_interval_frames: 10000
score:                                 # weight selection: greedy episodes scored by the LEARNED return only
  episodes: 2
  seed: 3000000
eval:                                  # the reported J_R / J_C of the selected weights: the main job's test episodes
  episodes: 20
  seed: 100000
  max_steps: null                      # null: the task's full episode
logger:
  backend: none                        # wandb | csv | tensorboard | none
  mode: offline
  project: torchrl-qvirl
  log_dir: logs
checkpoint:
  dir: null                            # DIR: each agent checkpoints under DIR/<task>/seed<k>/<agent>; the same command resumes
  every: 5000
threads: 1
progress: true
results_dir: outputs/safety_reward_sac # <task>_seed<k>.json per seed and <task>.md over the seeds
models_dir: outputs/safety_reward_sac/models   # the agents' weights, <task>/seed<k>/<agent>.pt
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
