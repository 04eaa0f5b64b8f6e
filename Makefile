# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the tests); `make docs` builds
# the documentation. All create and fill .venv first from constraints.txt (the verified pins; pyproject.toml
# holds the ranges): torch at its pin first (an open range pulls a multi-GB CUDA build), then the package with
# every extra and the tests, then safety-gymnasium with --no-deps (its pygame==2.1.0 has no 3.11 wheel);
# `make docs` adds the [docs] extra (sphinx, furo, sphinx-gallery, myst-parser) at its pins.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.installed-docs
CONSTRAINTS := constraints.txt
pin = $(shell grep -E '^$(1)==' $(CONSTRAINTS) | head -n 1)

.PHONY: demo test test-slow docs venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(call pin,torch)"
	$(PY) -m pip install -q -c $(CONSTRAINTS) -e ".[all,test]"
	$(PY) -m pip install -q --no-deps "$(call pin,safety-gymnasium)"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) recipes/safety_online.py

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -c $(CONSTRAINTS) -e ".[docs]"
	touch $(DOCS_STAMP)

# The site in docs/_build/html: the guide, the API reference, the tutorials (run by sphinx-gallery, a few
# minutes) and the reproduction page; any warning fails the build.
docs: $(DOCS_STAMP)
	$(PY) -m sphinx -b html -W --keep-going docs docs/_build/html

clean:
	rm -rf $(VENV) docs/_build docs/auto_tutorials docs/sg_execution_times.rst

# One command per result of the reproduction-status table (README.md): each writes into results/ on purpose
# (the recipes' own defaults write to the git-ignored outputs/). Costs on a 2-core CPU are in results/README.md.
SEEDS ?= 0 1 2
MUJOCO_TASKS ?= Hopper-v4 HalfCheetah-v4 Walker2d-v4
MUJOCO_DATASETS ?= medium medium-replay medium-expert
SAFETY_PAPER_TASKS ?= SafetyCarGoal1-v0 SafetyPointPush1-v0 SafetyRacecarCircle1-v0
NOLOG := progress=false logger.backend=none

.PHONY: reproduce-gridworld reproduce-classic-control reproduce-classic-control-200k reproduce-mujoco-datasets reproduce-mujoco-table \
	reproduce-mujoco-iql reproduce-safety reproduce-safety-paper-tasks reproduce-safety-reward-sac \
	reproduce-reward-transfer reproduce-inferred-alpha reproduce-risk-ladder

reproduce-gridworld: $(STAMP)  ## App. D: D.1 and D.2 beside the NUTS reference (results/gridworld_reference_*.json)
	$(PY) recipes/gridworld.py experiment=d1 kl=meanfield results_path=results/gridworld_d1_meanfield.json
	$(PY) recipes/gridworld.py experiment=d1 kl=full results_path=results/gridworld_d1_full.json
	for p in state_action state; do $(PY) recipes/gridworld.py experiment=d2 kl=full reward_parameterization=$$p \
		results_path=results/gridworld_d2_full_$$p.json; done
	$(PY) recipes/gridworld.py experiment=d2 kl=meanfield reward_parameterization=state_action \
		results_path=results/gridworld_d2_meanfield_state_action.json

reproduce-classic-control: $(STAMP)  ## Fig. 2: CartPole, Acrobot (3k iterations) and LunarLander (10k), 10 draws
	$(PY) recipes/classic_control.py 'envs=[CartPole-v1,Acrobot-v1]' seeds=10 train.iterations=3000 eval_episodes=300 \
		progress=false results_path=results/classic_control_cartpole_acrobot.json \
		plot_path=results/classic_control_cartpole_acrobot.png
	$(PY) recipes/classic_control.py 'envs=[LunarLander-v2]' seeds=10 train.iterations=10000 eval_episodes=300 \
		progress=false results_path=results/classic_control_lunarlander.json plot_path=results/classic_control_lunarlander.png
	$(PY) scripts/replot_classic_control.py results/classic_control_cartpole_acrobot.json \
		results/classic_control_lunarlander.json --out results/classic_control.png --json results/classic_control.json \
		--table results/classic_control.md

# Fig. 2 at the paper's length (App. C: 200k iterations, batch 64), one protocol for every method: one file per
# (env, method, trajectory count) in results/classic_control_200k/, 10 draws vmapped in one process; a cell whose
# file exists is kept, so the sweep can be stopped and resumed cell by cell (and within a cell from ckpt/).
CLASSIC_ENVS ?= LunarLander-v2 CartPole-v1 Acrobot-v1
CLASSIC_METHODS ?= qvirl bc avril
CLASSIC_SIZES ?= 1 3 7 10 15
CLASSIC_200K := results/classic_control_200k
reproduce-classic-control-200k: $(STAMP)  ## Fig. 2 at 200k iterations, cell by cell (~30 min a QVIRL cell on one core)
	for e in $(CLASSIC_ENVS); do for m in $(CLASSIC_METHODS); do for n in $(CLASSIC_SIZES); do \
		f=$(CLASSIC_200K)/$$e-$$m-$${n}traj.json; test -f $$f || OMP_NUM_THREADS=1 $(PY) recipes/classic_control.py \
		"envs=[$$e]" "methods=[$$m]" "num_trajectories=[$$n]" seeds=10 train.iterations=200000 eval_episodes=300 \
		held_out.trajectories=10 held_out.every=10000 \
		progress=false checkpoint.dir=ckpt/classic_control_200k results_path=$$f \
		plot_path=outputs/classic_control_200k/$$e-$$m-$${n}traj.png || exit 1; done; done; done
	$(PY) scripts/replot_classic_control.py $(CLASSIC_200K)/*.json --out results/classic_control_200k.png \
		--json results/classic_control_200k.json --table results/classic_control_200k.md

reproduce-mujoco-datasets: $(STAMP)  ## the D4RL-style datasets (git-ignored) from the committed experts and snapshots
	for t in $(MUJOCO_TASKS); do OMP_NUM_THREADS=1 $(PY) recipes/make_demos.py "envs=[$$t]" mujoco.dataset_steps=300000 \
		mujoco.demonstrations=false; done

reproduce-mujoco-table: reproduce-mujoco-datasets  ## Table 1, the paper's argmax apprentice, 9 rows x 3 seeds
	for t in $(MUJOCO_TASKS); do for d in $(MUJOCO_DATASETS); do $(PY) recipes/mujoco_offline.py "tasks=[$$t]" \
		"datasets=[$$d]" qvirl.iterations=20000 progress=false results_path=results/mujoco_offline/$$t-$$d.json \
		table_path=results/mujoco_offline/$$t-$$d.md checkpoint.dir=ckpt/mujoco_offline; done; done
	$(PY) scripts/make_mujoco_table.py $(foreach t,$(MUJOCO_TASKS),$(foreach d,$(MUJOCO_DATASETS),results/mujoco_offline/$(t)-$(d).json)) \
		--out results/mujoco_table.md

reproduce-mujoco-iql: reproduce-mujoco-datasets  ## Table 1 with SEABO's protocol: each reward labels the data, IQL learns
	for t in $(MUJOCO_TASKS); do for d in $(MUJOCO_DATASETS); do $(PY) recipes/mujoco_iql.py task=$$t dataset=$$d \
		"seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" progress=false checkpoint.dir=ckpt/mujoco_iql \
		results_dir=results/mujoco_iql; done; done
	$(PY) scripts/make_mujoco_iql_table.py results/mujoco_iql/*.json --into results/mujoco_iql.md

reproduce-safety: $(STAMP)  ## Table 2's imitation and safety claims: the default main job, 3 seeds, both tasks
	for k in $(SEEDS); do $(PY) recipes/safety_online.py $(NOLOG) seed=$$k results_dir=results \
		models_dir=models/safety_online; done
	for k in $(SEEDS); do $(PY) recipes/safety_online.py $(NOLOG) workers=1 seed=$$k env.name=SafetyCarGoal1-v0 \
		actor.compare_candidates=true results_dir=results/safety_study/car_policy models_dir=models/car_policy; done

reproduce-safety-paper-tasks: $(STAMP)  ## Table 2's three tasks with the paper's settings, 10k iterations, one seed
	for t in $(SAFETY_PAPER_TASKS); do $(PY) recipes/safety_online.py --config-name safety_online_paper env.name=$$t \
		train.iterations=10000 train.collect_every=1000 bc.iterations=10000 avril.iterations=10000 eval.episodes=20 \
		results_dir=results/paper_runs models_dir=models/paper_runs logger.backend=none; done
	$(PY) scripts/make_safety_table.py --results results results/paper_runs --out results/safety_table.md

reproduce-safety-reward-sac: $(STAMP)  ## SAC on the learned reward mu_R and on mu_R - kappa sigma_R (App. D.1's use)
	for task in SafetyPointGoal1-v0:reward_sac SafetyCarGoal1-v0:car_reward_sac; do t=$${task%%:*}; out=$${task##*:}; \
		for k in $(SEEDS); do $(PY) recipes/safety_online.py $(NOLOG) seed=$$k env.name=$$t \
			results_dir=outputs/$$out/posteriors models_dir=models/$$out/posteriors; done; \
		for k in $(SEEDS); do $(PY) recipes/safety_reward_sac.py env.name=$$t "seeds=[$$k]" \
			posteriors_dir=models/$$out/posteriors results_dir=results/safety_study/$$out models_dir=models/$$out/sac \
			checkpoint.dir=ckpt/$$out progress=false; done; done

reproduce-reward-transfer: $(STAMP)  ## DQN on the learned reward (CartPole, Acrobot)
	$(PY) recipes/reward_transfer.py progress=false results_path=results/reward_transfer.json \
		table_path=results/reward_transfer.md plot_path=results/reward_transfer.png

reproduce-inferred-alpha: $(STAMP)  ## alpha inferred with the reward (Sec. 5.1)
	$(PY) scripts/inferred_alpha.py

reproduce-risk-ladder: $(STAMP)  ## the risk ladder on the 7x7 hazard gridworld: known dynamics (NUTS + QVIRL), then Eq. 15, then an MLP encoder, then the point mass
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=exact "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		results_dir=results/risk_ladder
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=unknown_dynamics "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		results_dir=results/risk_ladder
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=unknown_dynamics "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		online.kl_set=visited_pairs results_dir=results/risk_ladder/variants/unknown_dynamics_visited_pairs \
		compare_with=results/risk_ladder/risk_ladder_exact.json
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=function_approximation "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		results_dir=results/risk_ladder
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=continuous_control "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		results_dir=results/risk_ladder
	OMP_NUM_THREADS=1 $(PY) recipes/risk_ladder.py rung=continuous_control "seeds=[$(shell echo $(SEEDS) | tr ' ' ',')]" \
		continuous_control.policies=true results_dir=results/risk_ladder/variants/continuous_control_policies
