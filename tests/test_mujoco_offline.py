"""recipes/mujoco_offline.py (Table 1): checks, the table, and a tiny end-to-end run on Hopper-v4 with a
small generated dataset."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import save_demonstrations
from torchrl_qvirl.data.rollouts import collect_demonstrations
from torchrl_qvirl.envs.mujoco import make_mujoco_env
from torchrl_qvirl.experts.mujoco import make_sac_actor
from torchrl_qvirl.record.merge import merge_results
from torchrl_qvirl.paper.mujoco import mujoco_table_markdown, normalised_score
from torchrl_qvirl.trainers.config_check import ConfigError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import mujoco_offline_utils  # noqa: E402


def _pool(path: Path, seed: int, num: int):
    torch.manual_seed(seed)
    actor = make_sac_actor("Hopper-v4", num_cells=(8,))  # an untrained policy: short episodes (it falls)
    pool, _ = collect_demonstrations(lambda: make_mujoco_env("Hopper-v4"), actor, num, seed=seed, max_steps=200,
                                     progress=False)
    env = make_mujoco_env("Hopper-v4")
    save_demonstrations(pool, path, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    return pool


def test_normalised_score_and_table():
    assert normalised_score(3234.3, -20.272305, 3234.3) == pytest.approx(100.0)
    assert normalised_score(-20.272305, -20.272305, 3234.3) == pytest.approx(0.0)
    rows = [{"task": "Hopper-v4", "dataset": "medium", "QVIRL": {"normalised_d4rl": [50.0, 70.0]},
             "BC": {"normalised_d4rl": [40.0, 40.0]}}]
    table = mujoco_table_markdown(merge_results([{"command": "python x", "rows": rows}]))
    assert "| Hopper-v4 | medium | 60.0 ± 10.0 | 40.0 ± 0.0 | – | – | 79.8 ± 2.3 | 80.9 ± 3.2 |" in table
    assert "not D4RL's" in table and "| total (1 rows) | | 60.0 | 40.0 | | | – | – |" in table
    # per-dataset jobs merge into one table, each job's command kept
    other = [{"task": "Hopper-v4", "dataset": "medium-expert",
              "QVIRL": {"normalised_d4rl": [90.0], "normalised_own_expert": [95.0]},
              "BC": {"normalised_d4rl": [20.0], "normalised_own_expert": [21.0]}}]
    config = {"qvirl": {"iterations": 7}, "bc": {"iterations": 5}, "seeds": 3, "eval": {"episodes": 10}}
    policy = {**config, "actor": {"kind": "policy", "iterations": 4}}
    merged = merge_results([{"command": "python x", "rows": rows, "config": config},
                            {"command": "python y", "rows": other, "config": config},
                            {"command": "python w", "rows": [{**rows[0], "apprentice": "policy"}], "config": policy}])
    table = mujoco_table_markdown(merged)
    assert table.count("Protocol: QVIRL 7 iterations (apprentice: argmax over 100 uniform candidates), BC 5 iterations, "
                       "3 seeds, 10 evaluation episodes per seed.") == 1
    assert "Protocol: QVIRL 7 iterations (TanhNormal policy apprentice, 4 steps on the posterior), BC 5" in table
    assert "Command: `python x`" in table and "Command: `python y`" in table
    assert "| Hopper-v4 | medium-expert | 90.0 ± 0.0 | 20.0 ± 0.0 | 95.0 ± 0.0 | 21.0 ± 0.0 |" in table
    assert "| Hopper-v4 | medium, policy apprentice | 60.0 ± 10.0 | 40.0 ± 0.0 |" in table
    assert "| total (3 rows) | | 210.0 | 100.0 |" in table
    # a risk-averse apprentice (Eq. 11) is named in the protocol and beside its dataset
    lcb = {**config, "actor": {"kind": "candidates", "mode": "quantile", "quantile": 0.1}}
    table = mujoco_table_markdown(merge_results([{"command": "python q", "config": lcb,
                                                  "rows": [{**rows[0], "apprentice_mode": "quantile"}]}]))
    assert "(apprentice: argmax over 100 uniform candidates, quantile score mu_Q - 1.28 sigma_Q)" in table
    assert "| Hopper-v4 | medium, quantile | 60.0 ± 10.0 |" in table
    refined = {**config, "actor": {"kind": "policy", "iterations": 4, "num_candidates": 20, "num_proposals": 5}}
    table = mujoco_table_markdown(merge_results([{"command": "python r", "config": refined, "rows": rows}]))
    assert "4 steps on the posterior, acting by the argmax over 20 candidates, 5 of them around the policy's action" in table
    with pytest.raises(KeyError, match="no 'records' or 'rows'"):
        merge_results([{"command": "python z"}])


def test_config_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "mujoco_offline.yaml")
    cfg.pop("defaults")
    cfg.pop("hydra")
    bad = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"expert_dir={tmp_path}", "datasets=[medium,expert]",
                                                       "qvirl.expert_kl_proportion=2", "seeds=0",
                                                       "actor.kind=argmax", "actor.iterations=0", "actor.propose=true",
                                                       "actor.mode=lcb", "actor.quantile=1", "actor.num_proposals=200"]))
    bad.tasks = ["Hopper-v4", "Ant-v4"]
    with pytest.raises(ConfigError) as err:
        mujoco_offline_utils.check_config(bad)
    for fragment in ("no expert pool at", "Ant-v4", "datasets[1]='expert'", "qvirl.expert_kl_proportion=2", "seeds=0",
                     "actor.kind='argmax'", "actor.iterations=0", "actor.propose=true needs actor.kind=policy",
                     "actor.mode=lcb needs actor.kappa", "actor.quantile=1", "actor.num_proposals > 0 needs actor.kind=policy",
                     "actor.num_proposals=200 exceeds actor.num_candidates=100"):
        assert fragment in str(err.value), str(err.value)


def test_apprentice_scores_eq11_with_the_configured_kappa():
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "mujoco_offline.yaml")
    assert mujoco_offline_utils.apprentice_kappa(cfg) == 0.0  # the default: the mean apprentice
    spec = make_mujoco_env("Hopper-v4").action_spec
    for mode, extra, kappa in (("lcb", ["actor.kappa=2.5"], 2.5), ("quantile", [], 1.2816)):
        c = OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"actor.mode={mode}", *extra]))
        assert mujoco_offline_utils.apprentice_kappa(c) == pytest.approx(kappa, abs=1e-4)
        encoder = QVIRLEncoder.mlp(11, None, action_dim=3, num_cells=(8,))
        loss = QVIRLLoss(encoder, num_expert=10, contrast=ContrastActions(action_spec=spec, num_contrast_actions=4))
        actor, policy, _ = mujoco_offline_utils.make_apprentice(c, "Hopper-v4", spec, None, None, loss, None, 0, "p")
        assert policy is None
        assert actor.kappa == pytest.approx(kappa, abs=1e-4)


def test_a_seeds_checkpoint_tag_is_independent_of_the_number_of_seeds(tmp_path):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "mujoco_offline.yaml")
    cfg.checkpoint.dir = str(tmp_path)
    more = OmegaConf.merge(cfg, OmegaConf.from_dotlist(["seeds=1", "bc.iterations=7", "actor.kind=policy"]))
    tag = lambda c, *extra: mujoco_offline_utils.checkpointer(c, "p", mujoco_offline_utils.POSTERIOR_KEYS + extra).tag
    assert tag(cfg) == tag(more)  # the posterior: not on seeds, bc or actor
    assert tag(cfg, "bc") != tag(more, "bc") and tag(cfg, "actor") != tag(more, "actor")
    assert tag(cfg) != tag(OmegaConf.merge(cfg, OmegaConf.from_dotlist(["qvirl.lr=0.01"])))
    # BC's tag: its own options and the network it shares with QVIRL, not QVIRL's loss options
    bc_tag = lambda c: mujoco_offline_utils.checkpointer(c, "p", mujoco_offline_utils.POSTERIOR_KEYS + ("bc",),
                                                         drop=mujoco_offline_utils.QVIRL_ONLY).tag
    assert bc_tag(cfg) == bc_tag(OmegaConf.merge(cfg, OmegaConf.from_dotlist(["qvirl.num_proposed_contrast=50", "qvirl.lr=0.1"])))
    assert bc_tag(cfg) != bc_tag(OmegaConf.merge(cfg, OmegaConf.from_dotlist(["qvirl.num_cells=[64,64]"])))
    # how the trained apprentice acts is not part of any tag; how its policy trains is
    acting = OmegaConf.merge(cfg, OmegaConf.from_dotlist(["actor.num_candidates=7", "actor.num_proposals=3"]))
    assert tag(cfg, "actor") == tag(acting, "actor") and "num_candidates" not in tag(cfg, "actor")["actor"]
    assert tag(cfg, "actor") != tag(OmegaConf.merge(cfg, OmegaConf.from_dotlist(["actor.lr=0.1"])), "actor")


@pytest.mark.slow
@pytest.mark.parametrize("actor_kind", ["candidates", "policy", "proposed"])
def test_recipe_end_to_end_on_a_small_generated_dataset(tmp_path, actor_kind):
    _pool(tmp_path / "demos" / "Hopper-v4", seed=0, num=2)
    _pool(tmp_path / "datasets" / "Hopper-v4-medium", seed=10, num=6)
    cmd = [sys.executable, "recipes/mujoco_offline.py", "tasks=[Hopper-v4]", "datasets=[medium]", "seeds=2",
           "qvirl.iterations=30", "qvirl.num_contrast_actions=8", "qvirl.batch_size=16", "qvirl.kl_batch_size=16",
           "actor.num_candidates=8", f"actor.kind={'policy' if actor_kind == 'proposed' else actor_kind}",
           f"actor.propose={actor_kind == 'proposed'}", "qvirl.num_proposed_contrast=4", "actor.iterations=20",
           f"actor.mode={'quantile' if actor_kind == 'policy' else 'mean'}",  # the policy on Eq. 11's 0.1-quantile score
           f"actor.num_proposals={4 if actor_kind == 'proposed' else 0}",  # the proposed policy acts through candidates
           "checkpoint.dir=" + str(tmp_path / "ckpt"), "bc.iterations=30", "eval.episodes=2", "progress=false",
           f"expert_dir={tmp_path / 'demos'}", f"dataset_dir={tmp_path / 'datasets'}", f"models_dir={tmp_path / 'models'}",
           f"results_path={tmp_path / 'r.json'}", f"table_path={tmp_path / 't.md'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "r.json").read_text())
    (row,) = out["rows"]
    assert row["task"] == "Hopper-v4" and row["dataset"] == "medium" and row["unlabelled_transitions"] > 0
    for method in ("QVIRL", "BC"):
        assert len(row[method]["returns"]) == 2 and all(len(r) == 2 for r in row[method]["returns"])
        assert len(row[method]["normalised_d4rl"]) == 2
    table = (tmp_path / "t.md").read_text()
    is_policy = actor_kind != "candidates"
    label = {"candidates": "medium", "policy": "medium, policy apprentice, quantile", "proposed": "medium, policy apprentice"}
    assert f"| Hopper-v4 | {label[actor_kind]} |" in table
    assert ("TanhNormal policy apprentice, 20 steps" in table) == (actor_kind == "policy")
    assert ("TanhNormal policy apprentice trained with the posterior, proposing 4 contrasts" in table) == (actor_kind == "proposed")
    assert ("4 of them around the policy's action" in table) == (actor_kind == "proposed")
    # the jointly trained posterior checkpoints apart from the plain one (its tag includes the actor)
    assert (tmp_path / "ckpt" / "Hopper-v4-medium" / "qvirl-proposed-seed1").exists() == (actor_kind == "proposed")
    assert (tmp_path / "ckpt" / "Hopper-v4-medium" / "policy-seed1").exists() == (actor_kind == "policy")
    policy = tmp_path / "models" / "Hopper-v4-medium" / "seed1" / "qvirl_policy.pt"
    assert policy.exists() == is_policy
    if is_policy:
        assert any(k.endswith("weight") for k in torch.load(policy))
        # the diagnostics read the saved posterior and apprentices back
        diag = [sys.executable, "scripts/mujoco_posterior_diagnostics.py", "--task", "Hopper-v4", "--models",
                str(tmp_path / "models" / "Hopper-v4-medium"), "--seeds", "0", "1", "--expert-dir", str(tmp_path / "demos"),
                "--candidates", "8", "--proposals", "4", "--num-cells", "128", "128", "--out", str(tmp_path / "diag.json")]
        proc = subprocess.run(diag, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        rows = json.loads((tmp_path / "diag.json").read_text())["seeds"]
        for part in ("demonstration", "held_out_expert", "held_out_expert_start"):
            row = rows["1"][part]
            assert 0.0 <= row["expert_beats_uniform"] <= 1.0 and row["mu_spread"] >= 0.0
            assert {"candidates_action_error", "uniform_action_error", "bc_action_error", "policy_action_error",
                    "candidates_kappa1.2816_action_error", "oracle_candidate_action_error", "refined_action_error"} <= set(row)
            assert row["sigma_expert"] > 0 and row["sigma_uniform"] > 0
    # the probe reads a saved apprentice back; with std 0 it is the recipe's own greedy evaluation
    probe = [sys.executable, "scripts/mujoco_apprentice_probe.py", "--task", "Hopper-v4", "--models",
             str(tmp_path / "models" / "Hopper-v4-medium"), "--seeds", "1", "--stds", "0", "0.5", "--episodes", "2",
             "--apprentice", "policy" if is_policy else "bc", "--velocity-index", "5", "--out", str(tmp_path / "probe.json")]
    proc = subprocess.run(probe, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    probed = json.loads((tmp_path / "probe.json").read_text())
    if actor_kind != "proposed":  # the proposed run acts through candidates, not the bare policy
        assert probed["returns"]["seed1/std0"] == pytest.approx(out["rows"][0]["QVIRL" if is_policy else "BC"]["returns"][1])
    assert probed["returns"]["seed1/std0.5"] != probed["returns"]["seed1/std0"]
    first = probed["first_episode"]["seed1/std0"]
    assert sum(first["reward_per_tenth"]) == pytest.approx(probed["returns"]["seed1/std0"][0], abs=0.05)
    from torchrl_qvirl import load_model

    assert load_model(tmp_path / "models" / "Hopper-v4-medium" / "seed1" / "qvirl", env=make_mujoco_env("Hopper-v4")).continuous


def test_d4rl_style_datasets_follow_the_definitions():
    from torchrl_qvirl.data import validate_demonstrations
    from torchrl_qvirl.data.mujoco_datasets import concat_pools, d4rl_style_datasets
    from torchrl_qvirl.data.rollouts import collect_transitions

    torch.manual_seed(0)
    expert, medium = make_sac_actor("Hopper-v4", num_cells=(8,)), make_sac_actor("Hopper-v4", num_cells=(8,))
    replay, _ = collect_transitions(lambda: make_mujoco_env("Hopper-v4"), medium, 30, seed=5, progress=False)
    pools, stats = d4rl_style_datasets(lambda: make_mujoco_env("Hopper-v4"), expert, medium, replay, 60, progress=False)
    assert set(pools) == {"medium", "medium-replay", "medium-expert"}
    assert pools["medium"].batch_size[0] >= 60 and pools["medium-replay"] is replay
    n_med = pools["medium"].batch_size[0]
    assert pools["medium-expert"].batch_size[0] == n_med + stats["expert_half"]["transitions"]
    torch.testing.assert_close(pools["medium-expert"][:n_med]["observation"], pools["medium"]["observation"])
    ids = pools["medium-expert"]["traj_id"]
    assert ids[n_med] == pools["medium"]["traj_id"].max() + 1  # trajectories stay distinct
    env = make_mujoco_env("Hopper-v4")
    for pool in pools.values():  # every dataset is a valid pool
        validate_demonstrations(pool, observation_spec=env.observation_spec["observation"], action_spec=env.action_spec)
    assert concat_pools(replay)["traj_id"].min() == 0
    # a lost replay: medium and medium-expert are still made, medium-replay is named missing
    pools, stats = d4rl_style_datasets(lambda: make_mujoco_env("Hopper-v4"), expert, medium, None, 60, progress=False)
    assert set(pools) == {"medium", "medium-expert"} and stats["medium-replay"] == {"missing": True}
    # a subset: only what is asked for is rolled out (no expert half without medium-expert)
    pools, stats = d4rl_style_datasets(lambda: make_mujoco_env("Hopper-v4"), expert, medium, replay, 60, progress=False,
                                       kinds=("medium",))
    assert set(pools) == {"medium"} and stats["expert_half"] is None
    pools, _ = d4rl_style_datasets(lambda: make_mujoco_env("Hopper-v4"), expert, medium, replay, 60, progress=False,
                                   kinds=("medium-replay",))
    assert set(pools) == {"medium-replay"}
    with pytest.raises(ValueError, match="subset"):
        d4rl_style_datasets(lambda: make_mujoco_env("Hopper-v4"), expert, medium, replay, 60, kinds=("expert",))


@pytest.mark.slow
def test_make_demos_builds_the_mujoco_pools(tmp_path):
    from torchrl_qvirl.experts.mujoco import save_sac_expert

    actor = make_sac_actor("Hopper-v4", num_cells=(8,))
    save_sac_expert(actor, tmp_path / "experts" / "Hopper-v4.pt", {"env_name": "Hopper-v4", "num_cells": [8]})
    snap = tmp_path / "datasets" / "Hopper-v4-medium-snapshot"
    save_sac_expert(actor, snap / "policy.pt", {"env_name": "Hopper-v4", "num_cells": [8]})
    _pool(snap / "replay", seed=3, num=2)
    cmd = [sys.executable, "recipes/make_demos.py", "envs=[Hopper-v4]", "num_trajectories=2", "mujoco.dataset_steps=50",
           f"expert_dir={tmp_path / 'experts'}", f"out_dir={tmp_path / 'demos'}", f"mujoco.dataset_dir={tmp_path / 'datasets'}",
           f"mujoco.snapshot_dir='{tmp_path}/datasets/{{task}}-medium-snapshot'"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from torchrl_qvirl.data import load_demonstrations

    assert load_demonstrations(tmp_path / "demos" / "Hopper-v4")["traj_id"].unique().numel() == 2
    for kind in ("medium", "medium-replay", "medium-expert"):
        assert load_demonstrations(tmp_path / "datasets" / f"Hopper-v4-{kind}").batch_size[0] > 0
    assert json.loads((tmp_path / "datasets" / "Hopper-v4.json").read_text())["dataset_steps"] == 50
    assert json.loads((tmp_path / "demos" / "Hopper-v4.json").read_text())["expert_mode"] == "deterministic"
    # the expert's samples instead, and the demonstrations only
    random = [a for a in cmd if not a.startswith("out_dir=")] + [f"out_dir={tmp_path / 'random'}", "mujoco.expert_mode=random",
                                                                "mujoco.only_demonstrations=true", f"mujoco.dataset_dir={tmp_path / 'none'}"]
    proc = subprocess.run(random, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sampled = load_demonstrations(tmp_path / "random" / "Hopper-v4")
    greedy = load_demonstrations(tmp_path / "demos" / "Hopper-v4")
    assert not torch.equal(sampled["action"][:5], greedy["action"][:5])  # same seeds, other actions
    assert json.loads((tmp_path / "random" / "Hopper-v4.json").read_text())["expert_mode"] == "random"
    assert not (tmp_path / "none").exists()


def test_collect_demonstrations_acts_greedy_or_samples_the_policy():
    from torchrl.envs.utils import ExplorationType

    torch.manual_seed(0)
    actor = make_sac_actor("Hopper-v4", num_cells=(8,))
    run = lambda mode: collect_demonstrations(lambda: make_mujoco_env("Hopper-v4"), actor, 1, seed=3, max_steps=20,
                                              progress=False, exploration_type=mode)[0]["action"]
    greedy, again = run(ExplorationType.DETERMINISTIC), run(ExplorationType.DETERMINISTIC)
    assert torch.equal(greedy, again)
    sampled = run(ExplorationType.RANDOM)
    assert not torch.equal(sampled[:3], greedy[:3])
