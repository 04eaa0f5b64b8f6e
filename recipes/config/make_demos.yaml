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
mujoco:                            # MuJoCo tasks: D4RL-style datasets (large: kept out of git)
  dataset_steps: 1000000           # transitions of medium and of each half of medium-expert (D4RL: 1M)
  expert_mode: deterministic       # the demonstrations: the SAC expert greedy (deterministic) | its samples (random; results/mujoco_table.md)
  only_demonstrations: false       # true: write the demonstration pool only (not the datasets)
  demonstrations: true             # false: leave the demonstration pool under out_dir as it is (write datasets only)
  datasets: [medium, medium-replay, medium-expert]   # which datasets to write (the expert is rolled out for medium-expert only)
  dataset_dir: datasets
  snapshot_dir: "datasets/{task}-medium-snapshot"   # the medium policy and replay saved by train_expert.py
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
