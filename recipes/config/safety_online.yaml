# Online QVIRL on Safety Gymnasium (Sec. 4.3, Table 2): QVIRL-mean vs QVIRL-RA (0.1-quantile) vs BC.
# Small defaults: `make demo` runs exactly this (SafetyPointGoal1-v0): an 8.4 min run on an idle 2-core machine, 9.6 min with the venv (12-16 min with another job on the other core; results/safety_study.md).
#   python recipes/safety_online.py env.name=SafetyCarGoal1-v0 actor.quantile=0.1 train.iterations=20000
#   python recipes/safety_online.py --config-name safety_online_paper env.name=SafetyPointPush1-v0
defaults:
  - _self_
  - override hydra/job_logging: stdout

env:
  name: SafetyPointGoal1-v0
  action_box: demonstrations  # every method acts, and draws candidates, in the box the demonstrations span (SafetyCarGoal1's expert: |a| <= 0.04 of [-1, 1]; the Point experts span all of it, so there it is the env's box) | env: the env's box
  action_box_margin: 0.0      # action_box=demonstrations: widen that box by this fraction of its width per side (clipped to the env's)
demos:
  num_trajectories: 10        # paper: 10 demonstrations that never violate the constraints
  seed: 0
  dir: demos                  # cached pool demos/<task>; made by the scripted expert when absent
  action_noise: 0.3           # a stochastic demonstrator, as the paper's CPO policy: the scripted expert's actions + Gaussian noise of std 0.3 x its largest |action| per coordinate (0: the deterministic controller); pool demos/<task>-noise<x> (results/safety_study.md)
model:
  num_cells: [128, 128]       # paper (MuJoCo/Safety): 2x128 ReLU, embedding 4
  activation: relu
  embedding_dim: 4
  standardize: true          # standardise observations with the demonstrations' mean/std
  init_scale: 1.0             # initial sigma_Q (the log-sigma head's bias); 7.09 = 1/sqrt(1-gamma^2), the implicit prior's level
  matmul_dtype: float32       # bfloat16: the encoder's hidden layers under autocast (kernel, Eq. 9, KL stay float32)
loss:
  alpha: 1.0
  gamma: 0.99
  prior_scale: 1.0            # reward prior N(0, 1)
  num_contrast_actions: 100   # App. B.3
  kl: full                    # full: joint Gaussian KL over each KL minibatch | meanfield (Eq. 10)
  kl_contrast_actions: 0      # >0: Eq. 10 also at this many uniform actions per KL state (App. B.3), next state of the row
  kl_contrast_weight: 1.0     # those actions count as this many extra actions of the state
  kl_contrast_next: recorded   # simulated: each of the kl_contrast_actions reaches its own next state, stepped in the simulator at collection (envs.SimulatedContrastActions)
  num_proposed_contrast: 0    # actor.kind=policy: this many of the Eq. 9 contrast actions sampled from the mean policy
  num_next_candidates: 100    # candidates of the next-state argmax (Eq. 6); actor.kind=policy: the mean policy's action is one
  contrast_boundary_prob: auto # each coordinate of the sampled actions on its nearer box face w.p. this; auto: the demonstrations' share of actions on a face, per coordinate (0: the paper's uniform; results/safety_study.md)
train:
  iterations: 8000
  batch_size: 64
  kl_batch_size: 64
  lr: 1.0e-3
  weight_decay: 1.0e-3
  collect_every: 500          # Adam steps between two apprentice collections
  frames_per_collect: 1000
  collect_envs: 1             # >1: collect from a SerialEnv (frames_per_collect split over the envs)
  action_noise: 0.3           # std of the Gaussian perturbation of the apprentice's actions (env.action_box=demonstrations: times that box's width over the env's, per coordinate)
  expert_kl_proportion: 0.5   # share of expert rows in the KL batch (the rest: online rows)
  kl_segment_length: 1        # >1: KL rows in runs of consecutive transitions (results/safety_tuning.md)
  kl_size_factor: null        # lambda: the KL weighs as lambda * N_E transitions (an expectation) instead of the growing KL set
  online_capacity: 200000
actor:
  kind: policy                # policy: TanhNormal apprentices trained alongside the posterior on mu_Q - kappa sigma_Q, the mean one proposing the loss's next action (the best imitator on both tasks, results/safety_study.md) | candidates: argmax over sampled actions (App. B.3, the paper's)
  quantile: 0.1               # QVIRL-RA maximises the 0.1-quantile: kappa = 1.2816
  alpha_init: 0.1             # actor.kind=policy: entropy coefficient (SAC-tuned to -act_dim entropy unless fixed_alpha)
  fixed_alpha: false
  policy_lr: 3.0e-4
  propose: true               # actor.kind=policy: the mean policy proposes the loss's next-state action (and contrasts)
  compare_candidates: false   # actor.kind=policy: also evaluate the candidate apprentices on the same posterior
  num_candidates: 100
  boundary_prob: auto         # as loss.contrast_boundary_prob, for the apprentice's candidates
  proposal: null              # null: uniform candidates (paper); bc: num_proposals of them around BC's action (App. B.3's suggestion)
  num_proposals: 50
  proposal_noise: 0.2         # std of the perturbations, as a fraction of half the action range
ensemble:
  members: 1                  # K posteriors (member k trained as the single run of seed K*seed + k), the apprentices score their mixture (the posterior ensemble, results/safety_study.md; BC-ensemble: the members' BCs averaged); 1: one posterior; actor.kind=policy: the apprentice policies are fitted to the mixture after the members train
baselines: [bc]               # any of bc, avril, avril_online
bc:
  iterations: 4000
  lr: 1.0e-3
avril:                        # AVRIL defaults of the reference code: no discount in the TD term, lambda 1
  iterations: 4000
  lr: 1.0e-3
  gamma: 1.0
  lambda_td: 1.0
eval:
  episodes: 20
  num_envs: 1                 # >1: chunks of episodes in a SerialEnv (the policy scores a batch; the MuJoCo/lidar step dominates here)
  seed: 100000                # test episodes are disjoint from the demonstration seeds
  max_steps: null             # null: the task's full episode (1000 steps; Circle 500)
logger:
  backend: wandb              # wandb | csv | tensorboard | none
  mode: offline               # offline: no account or network; online to upload
  project: torchrl-qvirl
  log_dir: logs
checkpoint:
  dir: null                   # DIR: every training loop checkpoints under DIR/<qvirl|bc|avril|avril_online>; the same command resumes
  every: 1000                 # iterations between checkpoints (and at SIGINT/SIGTERM)
seed: 0
threads: 1                    # intra-op threads of each process
workers: 2                    # processes (this machine's 2 cores): the ensemble's members train side by side and the test episodes are split among them; the same results as 1
progress: true
results_dir: outputs/safety_online   # commit a result by copying it to results/ (or a make reproduce-* target)
models_dir: outputs/safety_online/models   # final models: <task>/seed<k>/qvirl (save_model) and <method>.pt state_dicts
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
