# The risk ladder on the 7x7 hazard gridworld: does acting on mu - kappa sigma avoid a hazard that only the
# expert's absence reveals? One command per rung:
#   python recipes/risk_ladder.py rung=exact
#   python recipes/risk_ladder.py rung=unknown_dynamics
#   python recipes/risk_ladder.py rung=function_approximation
#   python recipes/risk_ladder.py rung=continuous_control   # the point mass in the unit square, continuous actions
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no <recipe>.log file in the working dir

rung: exact                        # exact (known dynamics) | unknown_dynamics (Eq. 15 on sampled transitions) |
                                   #   function_approximation (unknown_dynamics with an MLP encoder over the cell's coordinates) |
                                   #   continuous_control (the point-mass env, actions in [-1, 1]^2, the Safety recipe's pieces)
seeds: [0, 1, 2]                   # each seed: its own demonstrations (the slips), the same for every method
methods:                           # per rung; each method is <kind>_<reward parameterisation>
  exact: [nuts_state, full_state, full_state_action, meanfield_state_action]   # or nuts_state_action
  unknown_dynamics: [meanfield_state_action, full_state_action]
  function_approximation: [meanfield_state_action, full_state_action]
  continuous_control: [meanfield_state_action, full_state_action]
quantile: 0.1                      # risk-averse apprentices act on mu - kappa sigma, kappa = -Phi^-1(quantile) = 1.28
env:
  alpha: 10.0                      # the likelihood's Boltzmann rationality (true Q gaps ~0.1)
  prior_scale: 1.0                 # N(0, prior_scale^2) on every reward
  q_init_scale: prior              # the QVIRL encoders' initial sigma_Q above exact: prior (prior_scale) | horizon
                                   #   (prior_scale / (1 - gamma), the largest sigma_Q the prior implies) | a number
  runs_per_start: 2                # demonstration runs from each of the 4 expert starts
nuts:                              # the reference posterior (torchrl_qvirl.reference.nuts_reward_posterior)
  num_samples: 500                 # per chain
  num_chains: 2                    # one after another (seeds seed, seed + 1); R-hat across them
  warmup_steps: 500                # per chain: the dense mass matrix adapts in 49 (or 196) dimensions
  max_tree_depth: 6                # at most 64 leapfrog steps per sample
qvirl:
  iterations: 1500
  lr: 0.05
  embedding_dim: 4
  tie_scale: 0.1                   # std of R(s,a) - R(s) for the state parameterisation (full KL)
mlp:                               # function_approximation only: QVIRLEncoder.mlp over (row, col) mapped to [-1, 1]
  num_cells: [64, 64]              # hidden layers (ELU)
  embedding_dim: 4                 # the kernel embedding e(s, a)
  lr: 0.003                        # Adam, cosine-annealed to 1 % (the tabular rungs: qvirl.lr)
  iterations: 1500                 # gradient steps (online.collect_every applies as at unknown_dynamics)
online:                            # unknown_dynamics and function_approximation
  collect_every: 150               # gradient steps between collections by the perturbed mean apprentice
  episodes_per_start: 4
  epsilon: 0.3                     # each step a uniform action with this probability
  starts: expert                   # expert (the demonstrations' starts) | all (every non-terminal state)
  kl_set: replay                   # replay: the Safety recipe's QVIRLReplay mix (minibatches, KL summed over every stored
                                   #   transition) | visited_pairs: full batches, one unit of KL per distinct visited (s, a)
  batch_size: 64                   # replay: expert rows per minibatch, and as many KL rows
  expert_kl_proportion: 0.5        # replay: share of expert rows in the KL batch (the rest online), in (0, 1], as in safety_online
  online_capacity: 100000          # replay: online storage
continuous_control:                # torchrl_qvirl.envs.PointMassHazardEnv: x along the columns, y along the rows, cells of side 1/7
  slip_std: 0.02                   # Gaussian slip per coordinate and step (the env's generator)
  runs_per_start: 2                # demonstration runs of the scripted expert from each expert start (kept: never in the hazard)
  max_steps: 50                    # StepCounter cut of every episode (demonstrations, collection, evaluation)
  num_cells: [64, 64]              # QVIRLEncoder.mlp(2, None, action_dim=2) hidden layers (ELU); positions mapped to [-1, 1]
  embedding_dim: 4
  lr: 0.01                         # Adam, cosine-annealed to 1 % (best seed-0 fit of 0.001, 0.003, 0.01, 0.03)
  iterations: 1500                 # gradient steps
  batch_size: 64                   # expert rows per minibatch (QVIRLReplay)
  kl_batch_size: 64                # KL rows per minibatch
  expert_kl_proportion: 0.5        # share of expert rows in the KL batch (the rest online), in (0, 1]
  online_capacity: 100000
  collect_every: 150               # gradient steps between collections (ApprenticeCollector, the mean apprentice)
  frames_per_collect: 200          # env steps per collection
  action_noise: 0.3                # std of the Gaussian perturbation of the collecting apprentice's action
  collect_starts: expert           # expert (resets at the expert starts' centres) | all (every non-goal, non-hazard cell)
  num_contrast_actions: 100        # ContrastActions: uniform contrasts of Eq. 9 (and Eq. 6's next-state candidates)
  num_candidates: 100              # the candidate apprentices' uniform candidates (argmax of mu_Q or mu_Q - kappa sigma_Q)
  policies: false                  # true: also the policy apprentices (TanhNormal on E[mu_Q - kappa sigma_Q] + entropy), same update
  policy_lr: 3.0e-4                # their Adam lr (annealed with the rest)
  eval_episodes_per_start: 200     # test episodes from each test start's centre (the same slips for every apprentice)
  trajectories_drawn: 10           # test trajectories per start drawn on the maps
eval:
  episodes_per_start: 500          # test episodes from each test start
  max_steps: 50
  seed: 1000
compare_with: auto                 # above exact: draw each method's maps beside the rung below's, same seed: auto
                                   #   (<results_dir>/risk_ladder_<rung below>.json, when there: exact for
                                   #   unknown_dynamics, unknown_dynamics for function_approximation) | none | a path to a JSON
results_dir: outputs/risk_ladder

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
