# Exact gridworlds of App. D: tabular QVIRL with known dynamics vs an MCMC reference.
# Overrides, e.g.:  python recipes/gridworld.py experiment=d2 kl=meanfield results_path=out.json
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no <recipe>.log file in the working dir

experiment: d2                     # d1 (single unknown state) | d2 (3x3 with slip)
kl: full                           # meanfield (Eq. 10) | full (joint Gaussian KL over S·A)
reward_parameterization: state_action  # state_action: prior on every R(s,a) | state: R(s,·) tied (needs kl=full)
tie_scale: 1.0                     # std of R(s,a) - R(s) for reward_parameterization=state
embedding_dim: 4
iterations: 20000
lr: 0.1
seed: 0
risk_kappa: 2.0                    # D.1's risk-averse apprentice plans on mean - kappa * std
reference_path: results/gridworld_reference_${experiment}.json   # MCMC reference (scripts/make_gridworld_reference.py)
results_path: outputs/gridworld/gridworld_${experiment}.json
plot_path: null                    # default: results_path with .png
checkpoint:
  dir: null                        # DIR: the fit checkpoints under DIR; the same command resumes
  every: 2000
models_dir: outputs/gridworld/models       # the fitted posterior (save_model) under <models_dir>/<results_path stem>; null: not saved

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
