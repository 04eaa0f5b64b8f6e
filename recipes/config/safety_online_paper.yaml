# The paper's Safety Gymnasium settings (App. C.2): ~200k iterations, 10 demonstrations, 100 test
# episodes. Seeds are separate runs: python recipes/safety_online.py --config-name safety_online_paper seed=3
defaults:
  - safety_online
  - _self_

env:
  action_box: env             # the env's box, as in the committed results/safety_table.md runs (pinned: the small default uses the demonstrations')
demos:
  action_noise: 0.0           # the deterministic scripted expert of the committed results/safety_table.md runs
train:
  iterations: 200000
  collect_every: 2000
  action_noise: 0.3           # pinned here so that changes to the small default leave this config alone
  expert_kl_proportion: 0.5
loss:
  contrast_boundary_prob: 0.0 # the paper's uniform contrast actions (App. B.3)
actor:
  proposal: null              # the paper's uniform candidates (App. B.3)
  boundary_prob: 0.0
baselines: [bc, avril, avril_online]
bc:
  iterations: 200000
avril:
  iterations: 200000
eval:
  episodes: 100
progress: false
