# Experts, one env per run: DQN for classic control (paper Sec. 4.1), SAC for MuJoCo (Sec. 4.2, the `sac` section):
#   python recipes/train_expert.py env.name=CartPole-v1
#   python recipes/train_expert.py env.name=Acrobot-v1 collector.total_frames=200_000 seed=1
# Per-env hyperparameters live in `presets` below; the top-level entries read them through
# interpolation, so any of them can still be overridden on the command line.
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no train_expert.log file in the working dir

env:
  name: CartPole-v1            # CartPole-v1 | Acrobot-v1 | LunarLander-v2
  num_envs: 16                 # in-process gymnasium SyncVectorEnv copies stepped together
seed: 0
num_threads: 1                 # torch.set_num_threads: the 2 cores are shared

collector:
  total_frames: ${presets[${env.name}].total_frames}
  frames_per_batch: ${presets[${env.name}].frames_per_batch}
  init_random_frames: ${presets[${env.name}].init_random_frames}
  eps_start: 1.0
  eps_end: ${presets[${env.name}].eps_end}
  annealing_frames: ${presets[${env.name}].annealing_frames}

network:
  num_cells: [256, 256]
  activation: relu

buffer:
  size: 100_000
  batch_size: ${presets[${env.name}].batch_size}

optim:
  lr: ${presets[${env.name}].lr}
  max_grad_norm: 10.0

loss:
  gamma: ${presets[${env.name}].gamma}
  loss_function: smooth_l1
  double_dqn: true
  tau: ${presets[${env.name}].tau}               # SoftUpdate Polyak factor, per gradient step
  updates_per_frame: ${presets[${env.name}].updates_per_frame}

eval:
  interval_frames: ${presets[${env.name}].eval_interval_frames}
  episodes: 20                 # greedy episodes per periodic evaluation (model selection)
  seed: 1000                   # seeds of the periodic evaluations
  stop_return: ${presets[${env.name}].stop_return}   # stop early once a periodic eval reaches it
  final_episodes: 100          # the reported evaluation, on fresh seeds, of the selected weights
  final_seed: 100_000

output:
  checkpoint: outputs/experts/${env.name}.pt   # the recipes read experts/: copying one there is deliberate
  snapshot_dir: datasets/${env.name}-medium-snapshot   # MuJoCo only (large: kept out of git)
  results: outputs/experts/${env.name}.json
  save_best: true              # also write checkpoint + results (marked provisional) at every new best periodic score

sac:                           # MuJoCo tasks (Hopper-v4, HalfCheetah-v4, Walker2d-v4): SAC instead of DQN
  total_frames: 1_000_000
  frames_per_batch: 1000
  init_random_frames: 10_000
  utd_ratio: 1.0               # gradient updates per collected frame
  lr: 3.0e-4
  batch_size: 256
  buffer_size: 1_000_000
  gamma: 0.99
  tau: 0.005
  num_cells: [256, 256]
  eval_interval_frames: 10_000
  eval_episodes: 5             # greedy episodes per periodic evaluation (eval.episodes is classic control's)
  stop_score: null
  snapshot_score: auto         # auto: the task's medium return (a third of the target); the first evaluation at or
                               # above it saves the policy and the replay (D4RL's medium / medium-replay) to output.snapshot_dir

checkpoint:
  dir: null                    # DIR: checkpoint every `every` gradient updates and at SIGINT/SIGTERM; the same command resumes
  every: 5000

logger:
  backend: null                # null | csv | wandb (offline) -- torchrl.record.loggers.get_logger
  exp_name: dqn_expert_${env.name}

presets:
  CartPole-v1:
    total_frames: 100_000
    frames_per_batch: 256
    init_random_frames: 1_024
    eps_end: 0.04
    annealing_frames: 8_000
    lr: 2.3e-3
    batch_size: 64
    gamma: 0.99
    tau: 0.1
    updates_per_frame: 0.5
    eval_interval_frames: 5_000
    stop_return: 500.0
  Acrobot-v1:
    total_frames: 150_000
    frames_per_batch: 256
    init_random_frames: 2_000
    eps_end: 0.05
    annealing_frames: 12_000
    lr: 6.3e-4
    batch_size: 128
    gamma: 0.99
    tau: 0.005
    updates_per_frame: 0.5
    eval_interval_frames: 10_000
    stop_return: -80.0
  LunarLander-v2:
    total_frames: 300_000
    frames_per_batch: 256
    init_random_frames: 5_000
    eps_end: 0.05
    annealing_frames: 20_000
    lr: 6.3e-4
    batch_size: 128
    gamma: 0.99
    tau: 0.005
    updates_per_frame: 0.5
    eval_interval_frames: 10_000
    stop_return: 240.0

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
