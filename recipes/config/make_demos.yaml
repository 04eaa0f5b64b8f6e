# Roll experts out into demonstration pools (tensordict memmap directories under out_dir).
#   python recipes/make_demos.py envs=[CartPole-v1] num_trajectories=100 seed=0
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no <recipe>.log file in the working dir

envs: [CartPole-v1, Acrobot-v1, LunarLander-v2]
num_trajectories: 100
seed: 0
expert_dir: experts
out_dir: demos
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
