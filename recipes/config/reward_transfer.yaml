# Reward transfer (Sec. 3.2's reward posterior put to use): QVIRL learns a reward from a few
# demonstrations of each env; TorchRL's DQN then trains on the env with its reward replaced by the
# learned one (torchrl_qvirl.envs.QVIRLReward), selecting its weights by the learned return only;
# the agent's true return is reported beside the expert's.
#   python recipes/reward_transfer.py                                   # CartPole-v1 + Acrobot-v1, 3 seeds
#   python recipes/reward_transfer.py envs=[CartPole-v1] seeds=1 reward.mode=lcb reward.kappa=1.0
defaults:
  - _self_
  - override hydra/job_logging: stdout

envs: [CartPole-v1, Acrobot-v1]
seeds: 3                   # demonstration draws; seed k also seeds the QVIRL member and its DQN agent
num_trajectories: 3        # demonstrations per seed
demo_dir: demos            # pools made by recipes/make_demos.py
reward:
  mode: mean               # mean | lcb (mu_R - kappa sigma_R) | sample (one posterior draw per episode)
  kappa: 1.0
qvirl:                     # the classic-control settings of the paper (App. C.2), at 10k iterations
  iterations: 10000
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 1.0e-3
  num_cells: [64, 64]
  activation: elu
  embedding_dim: 4
  alpha: 1.0
  gamma: 0.99              # DQN uses the same discount: mu_Q's greedy policy is optimal for mu_R at this gamma
dqn:                       # torchrl_qvirl.trainers.dqn.DQNConfig per env (the experts' presets, no early stop)
  CartPole-v1:
    total_frames: 100000
    init_random_frames: 1024
    eps_end: 0.04
    annealing_frames: 8000
    lr: 2.3e-3
    batch_size: 64
    tau: 0.1
    eval_interval_frames: 5000
  Acrobot-v1:
    total_frames: 150000
    init_random_frames: 2000
    eps_end: 0.05
    annealing_frames: 12000
    lr: 6.3e-4
    batch_size: 128
    tau: 0.005
    eval_interval_frames: 10000
score:                     # model selection: greedy episodes scored by the LEARNED return (never the true one)
  episodes: 10
  seed: 3000000
eval:                      # the reported true return of the selected weights
  episodes: 100
  seed: 2000000
checkpoint:
  dir: null                # DIR: the QVIRL fit and each DQN agent checkpoint under DIR; the same command resumes
  every: 5000
threads: 1
progress: true
models_dir: outputs/reward_transfer/models   # QVIRL posteriors (save_model) and DQN agents, per env and seed
results_path: outputs/reward_transfer/reward_transfer.json
table_path: outputs/reward_transfer/reward_transfer.md
plot_path: outputs/reward_transfer/reward_transfer.png
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
