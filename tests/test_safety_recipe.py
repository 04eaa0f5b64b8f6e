"""A tiny end-to-end run of recipes/safety_online.py: JSON table, PNG, offline wandb run."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # the whole recipe with every baseline, on the default policy apprentices, 2 workers (~2-3 min)
def test_safety_online_recipe_end_to_end(tmp_path):
    cmd = [
        sys.executable, "recipes/safety_online.py",
        "train.iterations=200", "train.collect_every=100", "train.frames_per_collect=100",
        "bc.iterations=100", "avril.iterations=100", "baselines=[bc,avril,avril_online]", "eval.episodes=3", "eval.num_envs=2", "train.collect_envs=2", "eval.max_steps=100", "demos.num_trajectories=1",
        "loss.num_contrast_actions=20", "actor.num_candidates=20",
        f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / 'results'}", f"models_dir={tmp_path / 'models'}",
        f"logger.log_dir={tmp_path / 'logs'}", "progress=false",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "results" / "safety_SafetyPointGoal1-v0.json").read_text())
    assert set(out["table"]) == {"QVIRL-mean", "QVIRL-RA", "BC", "AVRIL", "AVRIL-online"}
    # the defaults: one posterior, TanhNormal apprentices trained with it, test episodes over 2 workers
    assert out["config"]["ensemble"]["members"] == 1 and out["config"]["workers"] == 2
    assert out["config"]["actor"]["kind"] == "policy"
    assert {"QVIRL-mean/loss_actor", "QVIRL-RA/score_mean"} <= set(out["history"][-1])
    for row in out["table"].values():
        assert len(row["episode_reward"]) == 3 and len(row["episode_cost"]) == 3
        assert row["mean_cost"] >= 0.0 and row["sem_cost"] >= 0.0
    # demonstrations never violate the constraints
    assert out["demonstrations"]["num_trajectories"] == 1
    from torchrl_qvirl.data import load_demonstrations

    # the default demonstrator is the noisy scripted expert, its pool cached beside the clean one it is scaled by
    assert out["demonstrations"]["action_noise"] == 0.3
    for stem in ("SafetyPointGoal1-v0", "SafetyPointGoal1-v0-noise0.3"):
        pool = load_demonstrations(tmp_path / "demos" / stem)
        assert pool.batch_size[0] >= 100 and float(pool["next", "cost"].abs().sum()) == 0.0
    assert out["train"]["online_frames"] == 200  # two collections of 100 frames
    assert (tmp_path / "results" / "safety_SafetyPointGoal1-v0.png").stat().st_size > 0
    runs = list((tmp_path / "logs" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb")), "no offline wandb run directory with logged data"
    assert "J_R" in proc.stdout and "QVIRL-RA" in proc.stdout and "AVRIL-online" in proc.stdout
    # the final models are saved: the posterior reloads, the baselines' weights are there
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs.safety import make_safety_env

    models = tmp_path / "models" / "SafetyPointGoal1-v0" / "seed0"
    loaded = load_model(models / "qvirl", env=make_safety_env("SafetyPointGoal1-v0"))
    assert loaded.continuous and loaded.num_contrast_actions == 20
    assert {p.name for p in models.glob("*.pt")} >= {"QVIRL-mean.pt", "QVIRL-RA.pt", "BC.pt", "AVRIL.pt", "AVRIL-online.pt"}


@pytest.mark.parametrize("override, message", [
    ("baselines=[bc,gail]", "baselines[1]='gail': must be one of bc, avril, avril_online"),
    ("actor.proposal=sac", "actor.proposal='sac': must be one of [None, 'bc']"),
    ("actor.kind=grid", "actor.kind='grid': must be one of ['candidates', 'policy']"),
    ("env.name=SafetyPointButton1-v0", "demos.dir=DIR"),  # no scripted controller: how to bring demonstrations
    ("ensemble.members=0", "ensemble.members=0: must be in [1"),
    ("workers=0", "workers=0: must be in [1"),
    ("ensemble.members=2 actor.proposal=bc", "ensemble.members > 1 scores the members' mixture"),
])
def test_safety_online_recipe_rejects_broken_config(tmp_path, override, message):
    cmd = [sys.executable, "recipes/safety_online.py", *override.split(), f"results_dir={tmp_path}",
           "logger.backend=none", "progress=false"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and message in proc.stderr
    assert not list(tmp_path.glob("*.json"))


@pytest.mark.slow
def test_safety_online_recipe_new_options_end_to_end(tmp_path):
    """A tiny run with the Safety recipe's options together: TanhNormal apprentices proposing contrasts and
    the next action, candidate apprentices compared on the same posterior, bf16 hidden layers, the
    KL as an expectation (kl_size_factor), face atoms from the demonstrations' face share (auto)."""
    cmd = [
        sys.executable, "recipes/safety_online.py",
        "train.iterations=60", "train.collect_every=30", "train.frames_per_collect=50", "bc.iterations=20",
        "eval.episodes=1", "eval.max_steps=30", "demos.num_trajectories=1", "loss.num_contrast_actions=8",
        "actor.num_candidates=8", "actor.kind=policy", "actor.compare_candidates=true", "loss.num_proposed_contrast=4",
        "loss.num_next_candidates=4", "model.matmul_dtype=bfloat16", "train.kl_size_factor=1.0",
        "loss.contrast_boundary_prob=auto", "actor.boundary_prob=auto",
        f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / 'results'}", f"models_dir={tmp_path / 'models'}",
        "logger.backend=none", "progress=false",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "results" / "safety_SafetyPointGoal1-v0.json").read_text())
    assert set(out["table"]) == {"QVIRL-mean", "QVIRL-RA", "QVIRL-mean (candidates)", "QVIRL-RA (candidates)", "BC"}
    assert {"QVIRL-mean/loss_actor", "QVIRL-RA/entropy"} <= set(out["history"][-1])
    assert out["train"]["online_frames"] == 100


@pytest.mark.slow
def test_safety_online_recipe_resumes_after_a_kill(tmp_path):
    """checkpoint.dir=DIR: a run killed (SIGKILL) after a QVIRL checkpoint and started again with the same
    command ends with the same result table (timings aside) as an uninterrupted run."""
    import os
    import signal
    import time

    import torch

    base = [sys.executable, "recipes/safety_online.py", "train.iterations=120", "train.collect_every=40",
            "train.frames_per_collect=40", "bc.iterations=30", "eval.episodes=2", "eval.max_steps=40",
            "demos.num_trajectories=1", "loss.num_contrast_actions=8", "actor.num_candidates=8",
            f"demos.dir={tmp_path / 'demos'}", f"models_dir={tmp_path / 'models'}", "logger.backend=none", "progress=false",
            "checkpoint.every=20"]  # the default apprentices: TanhNormal policies, resumed with the posterior
    ref = subprocess.run(base + [f"results_dir={tmp_path / 'a'}"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert ref.returncode == 0, ref.stderr[-3000:]
    cmd = base + [f"results_dir={tmp_path / 'b'}", f"checkpoint.dir={tmp_path / 'ckpt'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = tmp_path / "ckpt" / "qvirl" / "checkpoint.pt"
    deadline = time.time() + 600
    while not (target.exists() and torch.load(target, weights_only=False)["iteration"] >= 40):
        assert proc.poll() is None and time.time() < deadline, "the run ended before it could be killed"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    resumed = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a = json.loads((tmp_path / "a" / "safety_SafetyPointGoal1-v0.json").read_text())
    b = json.loads((tmp_path / "b" / "safety_SafetyPointGoal1-v0.json").read_text())
    assert b["train"]["resumed_from"] >= 40
    assert a["table"] == b["table"] and a["history"] == b["history"]


@pytest.mark.slow  # a tiny run with simulator branches (simulated contrasts): collection steps 4 branches per state
def test_safety_online_recipe_with_simulated_contrasts(tmp_path):
    cmd = [sys.executable, "recipes/safety_online.py", "train.iterations=200", "train.collect_every=100",
           "train.frames_per_collect=100", "bc.iterations=50", "eval.episodes=1", "eval.max_steps=50",
           "demos.num_trajectories=1", "loss.num_contrast_actions=20", "actor.num_candidates=20",
           "loss.kl_contrast_actions=4", "loss.kl_contrast_next=simulated", "loss.kl=meanfield", "actor.kind=candidates",
           f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / 'results'}", f"models_dir={tmp_path / 'models'}",
           f"checkpoint.dir={tmp_path / 'ckpt'}", "logger.backend=none", "progress=false"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "results" / "safety_SafetyPointGoal1-v0.json").read_text())
    assert out["train"]["online_frames"] == 200
    # the online storage holds the branches: 4 actions and their next observations per stored transition
    state = torch.load(tmp_path / "ckpt" / "qvirl" / "checkpoint.pt", weights_only=False)
    online = state["stateful"]["replay"]["sources"]["online"]["_storage"]["_storage"]
    assert online["contrast_action"].shape[-2:] == (4, 2) and online["contrast_next_observation"].shape[-2:] == (4, 60)
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs.safety import make_safety_env

    loss = load_model(tmp_path / "models" / "SafetyPointGoal1-v0" / "seed0" / "qvirl", env=make_safety_env("SafetyPointGoal1-v0"))
    assert loss.kl_contrast_next == "simulated" and loss.kl_contrast_actions == 4


@pytest.mark.slow
def test_safety_online_recipe_demonstration_action_box(tmp_path):
    """env.action_box=demonstrations on SafetyCarGoal1 (an expert acting in |a| <= ~0.04 of a [-1, 1]
    box): the posterior draws its candidates in the demonstrations' box, and the saved model still
    reloads against the env (whose spec it records)."""
    cmd = [
        sys.executable, "recipes/safety_online.py", "env.name=SafetyCarGoal1-v0", "env.action_box=demonstrations", "actor.kind=candidates",
        "train.iterations=40", "train.collect_every=20", "train.frames_per_collect=40", "bc.iterations=20",
        "eval.episodes=1", "eval.max_steps=20", "demos.num_trajectories=1", "loss.num_contrast_actions=8",
        "actor.num_candidates=8",
        f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / 'results'}", f"models_dir={tmp_path / 'models'}",
        "logger.backend=none", "progress=false",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from torchrl_qvirl import load_model
    from torchrl_qvirl.data import load_demonstrations
    from torchrl_qvirl.envs.safety import make_safety_env

    loss = load_model(tmp_path / "models" / "SafetyCarGoal1-v0" / "seed0" / "qvirl", env=make_safety_env("SafetyCarGoal1-v0"))
    demos = load_demonstrations(tmp_path / "demos" / "SafetyCarGoal1-v0-noise0.3")["action"]
    torch.testing.assert_close(loss.action_low, demos.min(0).values)
    torch.testing.assert_close(loss.action_high, demos.max(0).values)
    assert float(loss.action_high.max()) < 0.2


@pytest.mark.slow
def test_safety_online_recipe_ensemble_members_are_the_single_runs(tmp_path):
    """ensemble.members=2: run seed 0 trains members 0 and 1, member 1 exactly as the single run of seed 1
    (its posterior and its BC equal); the apprentices score the mixture, BC-ensemble averages the members' BCs.
    The ensemble runs with workers=2 (members in two processes, the test episodes split between them), the
    single run in this process: the same member; the workers' training curves reach the run's CSV logger."""
    def run(*overrides, out):
        cmd = [sys.executable, "recipes/safety_online.py", "train.iterations=40", "train.collect_every=20",
               "train.frames_per_collect=40", "bc.iterations=20", "eval.episodes=1", "eval.max_steps=20",
               "demos.num_trajectories=1", "loss.num_contrast_actions=8", "actor.num_candidates=8",
               f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / out / 'results'}",
               f"models_dir={tmp_path / out / 'models'}", "logger.backend=none", "progress=false", *overrides]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return tmp_path / out

    ensemble = run("ensemble.members=2", "actor.kind=candidates", "seed=0", "workers=2", "eval.episodes=3", "logger.backend=csv",
                   f"logger.log_dir={tmp_path / 'logs'}", out="ensemble")
    single = run("seed=1", "actor.kind=candidates", "workers=1", out="single")
    out = json.loads((ensemble / "results" / "safety_SafetyPointGoal1-v0_ensemble2.json").read_text())
    assert set(out["table"]) == {"QVIRL-mean", "QVIRL-RA", "BC", "BC-ensemble"}
    assert [m["seed"] for m in out["members"]] == [0, 1]
    assert out["train"]["online_frames"] == sum(m["train"]["online_frames"] for m in out["members"]) == 160
    from torchrl_qvirl import load_model
    from torchrl_qvirl.envs.safety import make_safety_env

    env = make_safety_env("SafetyPointGoal1-v0")
    task = "SafetyPointGoal1-v0"
    member = load_model(ensemble / "models" / task / "seed1" / "qvirl", env=env).state_dict()
    alone = load_model(single / "models" / task / "seed1" / "qvirl", env=env).state_dict()
    assert member.keys() == alone.keys()
    for key in alone:
        torch.testing.assert_close(member[key], alone[key], rtol=0, atol=0, msg=key)
    bc_member = torch.load(ensemble / "models" / task / "seed1" / "BC.pt", weights_only=True)
    bc_alone = torch.load(single / "models" / task / "seed1" / "BC.pt", weights_only=True)
    assert all(torch.equal(bc_member[k], bc_alone[k]) for k in bc_alone)
    # member 0's posterior differs from member 1's: the members are not copies
    member0 = load_model(ensemble / "models" / task / "seed0" / "qvirl", env=env).state_dict()
    assert any(not torch.equal(member0[k], member[k]) for k in member if member[k].is_floating_point())
    assert {p.name for p in (ensemble / "models" / task / "ensemble2" / "seed0").glob("*.pt")} >= {"QVIRL-mean.pt", "BC-ensemble.pt"}
    # each of the 3 test episodes reported once (2 + 1 between the workers)
    assert all(len(out["table"][m]["episode_reward"]) == 3 for m in out["table"])
    scalars = tmp_path / "logs" / "safety_online-SafetyPointGoal1-v0-seed0" / "scalars"
    for member_seed in (0, 1):
        rows = (scalars / f"seed{member_seed}" / "train" / "loss_likelihood.csv").read_text().split()
        assert [int(r.split(",")[0]) for r in rows] == [0, 39]  # logged at iteration 0 and the last
        assert float(rows[-1].split(",")[1]) == pytest.approx(out["members"][member_seed]["history"][-1]["loss_likelihood"])


@pytest.mark.slow
def test_safety_online_recipe_policy_apprentices_over_an_ensemble(tmp_path):
    """actor.kind=policy with ensemble.members=2: each member trains its own policies (proposing its loss's
    next action); the recipe then fits fresh mean and RA policies to the members' mixture for train.iterations
    steps each, on the demonstrations and both members' online transitions, and evaluates them beside the
    candidate apprentices of the same mixture."""
    cmd = [sys.executable, "recipes/safety_online.py", "train.iterations=40", "train.collect_every=20",
           "train.frames_per_collect=40", "bc.iterations=20", "eval.episodes=2", "eval.max_steps=20",
           "demos.num_trajectories=1", "loss.num_contrast_actions=8", "actor.num_candidates=8",
           "ensemble.members=2", "workers=2", "actor.kind=policy", "actor.compare_candidates=true",
           f"demos.dir={tmp_path / 'demos'}", f"results_dir={tmp_path / 'results'}",
           f"models_dir={tmp_path / 'models'}", "logger.backend=none", "progress=false"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "results" / "safety_SafetyPointGoal1-v0_ensemble2.json").read_text())
    assert set(out["table"]) == {"QVIRL-mean", "QVIRL-RA", "QVIRL-mean (candidates)", "QVIRL-RA (candidates)",
                                 "BC", "BC-ensemble"}
    for member in out["members"]:  # the members trained their own policies alongside their posteriors
        assert {"QVIRL-mean/loss_actor", "QVIRL-RA/score_mean"} <= set(member["history"][-1])
    fits = out["ensemble_policies"]
    assert set(fits) == {"QVIRL-mean", "QVIRL-RA"}
    for history in fits.values():
        assert history[-1]["iteration"] == 39 and {"loss_actor", "score_mean", "entropy"} <= set(history[-1])
    # the RA policy is fitted to a lower score than the mean one (κ > 0 subtracts κσ̄ > 0)
    assert fits["QVIRL-RA"][-1]["score_mean"] < fits["QVIRL-mean"][-1]["score_mean"]
    saved = {p.name for p in (tmp_path / "models" / "SafetyPointGoal1-v0" / "ensemble2" / "seed0").glob("*.pt")}
    assert {"QVIRL-mean.pt", "QVIRL-RA.pt", "BC-ensemble.pt"} <= saved
