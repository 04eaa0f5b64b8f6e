# The paper's Safety Gymnasium lengths (App. C.2): ~200k iterations, 10 demonstrations, 100 test
# episodes, the three baselines. Everything else is the small default's (safety_online.yaml), which
# the study chose on three seeds (results/safety_study.md): the stochastic demonstrator
# (demos.action_noise=0.3, as the paper's CPO policy), the demonstrations' action box, face atoms at
# the demonstrations' share. The paper's literal choices instead: env.action_box=env
# demos.action_noise=0.0 loss.contrast_boundary_prob=0.0 actor.boundary_prob=0.0.
# Seeds are separate runs: python recipes/safety_online.py --config-name safety_online_paper seed=3
defaults:
  - safety_online
  - _self_

train:
  iterations: 200000
  collect_every: 2000
ensemble:
  members: 1                  # one posterior per run, as in results/safety_table.md (3 members: 3x the 200k iterations)
actor:
  kind: candidates            # the paper's apprentice (App. B.3: argmax over sampled actions), as results/paper_runs ran
baselines: [bc, avril, avril_online]
bc:
  iterations: 200000
avril:
  iterations: 200000
eval:
  episodes: 100
progress: false
