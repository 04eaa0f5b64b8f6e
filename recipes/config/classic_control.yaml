# Strictly-batch imitation on classic control (Sec. 4.1, Fig. 2): QVIRL vs AVRIL vs BC.
# The paper's settings (App. C.2): 2x64 ELU, embedding 4, Adam 1e-3, weight decay 1e-3, batch 64,
# alpha 1, gamma 0.99, prior N(0,1) (LunarLander N(0,5^2), from the env table), ~200k iterations,
# 10 demo draws, 300 test episodes.
#   python recipes/classic_control.py envs=[CartPole-v1] methods=[qvirl] num_trajectories=[1] seeds=2 train.iterations=300 eval_episodes=5
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no <recipe>.log file in the working dir

envs: [CartPole-v1, Acrobot-v1, LunarLander-v2]
methods: [qvirl, avril, bc]
num_trajectories: [1, 3, 7, 10, 15]
seeds: 10                  # demo draws (and network seeds) per configuration, trained together with vmap
eval_episodes: 300
eval_seed: 1000000         # evaluation episodes are disjoint from the demonstration seeds
demo_dir: demos            # pools made by recipes/make_demos.py
train:
  iterations: 200000
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 1.0e-3
  num_cells: [64, 64]
  activation: elu
  embedding_dim: 4
  alpha: 1.0
  gamma: 0.99
  avril_gamma: 1.0         # AVRIL reference code: no discount in the TD term
  avril_lambda: 1.0
held_out:                  # the training length chosen on demonstrations only (never on test episodes)
  trajectories: 0          # > 0: per draw, this many pool trajectories outside the draw are held out; every `every`
                           #   steps each member of `methods` is scored on them (greedy action accuracy), and the
                           #   member at its best score is also evaluated, as "<method>-held-out" with its length
  every: 10000
  methods: [bc]
checkpoint:
  dir: null                # DIR: each (env, method, trajectory count) checkpoints under DIR; the same command resumes
  every: 5000
threads: 1
progress: true
models_dir: outputs/classic_control/models   # final models: QVIRL posteriors (save_model) and BC/AVRIL state_dicts
results_path: outputs/classic_control/classic_control.json
plot_path: outputs/classic_control/classic_control.png
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
