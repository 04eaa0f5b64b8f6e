"""The risk-ladder recipe's pieces (the KL set of the unknown-dynamics rung, the cells' coordinates and the
MLP encoder's tables of the function-approximation rung, the apprentices read from posterior tables, the
evaluation from the test starts) and the recipe itself at tiny sizes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_qvirl.envs.hazard_gridworld import hazard_gridworld, perturbed_transitions

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
from risk_ladder_utils import (  # noqa: E402
    PosteriorTables,
    apprentice_policies,
    cell_coordinates,
    evaluate_policy,
    load_tables,
    summarise_seeds,
    tables_to_json,
    to_coordinates,
    uncertainty_diagnostics,
    visited_kl_rows,
)

VENV_PYTHON = ROOT / ".venv" / "bin" / "python"
UP, RIGHT = 0, 1


@pytest.fixture(scope="module")
def experiment():
    return hazard_gridworld(seed=0)


def test_visited_kl_rows_give_each_visited_pair_one_unit_of_kl(experiment):
    exp = experiment
    online = perturbed_transitions(exp.mdp, exp.mdp.optimal_q().argmax(-1), exp.expert_starts, 3, epsilon=0.5,
                                   generator=torch.Generator().manual_seed(0))
    transitions = torch.cat([exp.demonstrations.select(*online.keys(include_nested=True, leaves_only=True)), online])
    rows = visited_kl_rows(transitions)
    s, a = rows.get("observation").argmax(-1), rows.get("action")
    n = rows.get(("next", "observation")).argmax(-1)
    triples = {(int(x), int(y), int(z)) for x, y, z in zip(s, a, n)}
    assert len(triples) == rows.shape[0]  # distinct (s, a, s')
    all_s = transitions.get("observation").argmax(-1)
    all_a = transitions.get("action")
    all_n = transitions.get(("next", "observation")).argmax(-1)
    assert triples == {(int(x), int(y), int(z)) for x, y, z in zip(all_s, all_a, all_n)}
    pair = s * 4 + a
    per_pair = torch.zeros(exp.mdp.num_states * 4).index_add_(0, pair, rows.get("kl_weight"))
    visited = torch.unique(all_s * 4 + all_a)
    torch.testing.assert_close(per_pair[visited], torch.ones(visited.numel()))
    assert per_pair.sum().item() == pytest.approx(visited.numel(), rel=1e-5)
    # a slipped transition of a pair with several next states carries its empirical frequency
    k = int(torch.argmin(rows.get("kl_weight")))
    chosen = (all_s == s[k]) & (all_a == a[k])
    expected = ((all_n == n[k]) & chosen).sum() / chosen.sum()
    assert rows.get("kl_weight")[k].item() == pytest.approx(float(expected))


def test_cells_map_to_coordinates_in_the_unit_box(experiment):
    exp = experiment
    coords = cell_coordinates(exp)
    assert coords.shape == (49, 2)
    torch.testing.assert_close(coords[0], torch.tensor([-1.0, -1.0]))          # (0, 0)
    torch.testing.assert_close(coords[6], torch.tensor([-1.0, 1.0]))           # (0, 6)
    torch.testing.assert_close(coords[exp.goal], torch.tensor([0.0, 1.0]))     # (3, 6)
    torch.testing.assert_close(coords[48], torch.tensor([1.0, 1.0]))           # (6, 6)
    assert torch.unique(coords, dim=0).shape[0] == 49
    demos = exp.demonstrations
    mapped = to_coordinates(demos, coords)
    torch.testing.assert_close(mapped.get("observation"), coords[demos.get("observation").argmax(-1)])
    torch.testing.assert_close(mapped.get(("next", "observation")), coords[demos.get(("next", "observation")).argmax(-1)])
    assert torch.equal(mapped.get("action"), demos.get("action"))
    assert demos.get("observation").shape[-1] == 49                             # the input is left one-hot


def test_q_table_of_an_mlp_encoder_is_the_encoder_at_every_cell(experiment):
    from tensordict import TensorDict
    from risk_ladder import q_table

    from torchrl_qvirl import QVIRLEncoder, QVIRLLoss

    exp = experiment
    coords = cell_coordinates(exp)
    torch.manual_seed(0)
    encoder = QVIRLEncoder.mlp(obs_dim=2, num_actions=4, embedding_dim=3, num_cells=[16, 16])
    loss = QVIRLLoss(encoder, alpha=exp.alpha, gamma=exp.mdp.gamma, kl="full")
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    batch = to_coordinates(exp.demonstrations, coords)
    for _ in range(20):  # trained parameters, away from the encoder's initial ones
        out = loss(batch)
        optimizer.zero_grad()
        (out["loss_likelihood"] + out["loss_kl"]).backward()
        optimizer.step()
    q_loc, q_scale = q_table(loss, coords)
    assert q_loc.shape == q_scale.shape == (exp.mdp.num_states, 4)
    trained = loss.standalone_encoder()
    for s in range(exp.mdp.num_states):
        cell = trained(TensorDict(observation=coords[s:s + 1], batch_size=[1]))
        torch.testing.assert_close(q_loc[s], cell["q_loc"][0].detach())
        torch.testing.assert_close(q_scale[s], cell["q_scale"][0].detach())
    with pytest.raises(ValueError, match="needs the states' observations"):
        q_table(loss)
    tabular = QVIRLLoss(QVIRLEncoder.tabular(exp.mdp.num_states, 4), alpha=exp.alpha, gamma=exp.mdp.gamma)
    torch.testing.assert_close(q_table(tabular)[1], torch.ones(exp.mdp.num_states, 4))  # the table, σ_Q at init_scale


def test_reward_by_visits_is_eq_15_per_pair_and_the_initial_scale_follows_the_config(experiment):
    from omegaconf import OmegaConf
    from risk_ladder import q_init_scale, reward_by_visits
    from tensordict import TensorDict

    from torchrl_qvirl import QVIRLEncoder, QVIRLLoss

    exp = experiment
    mdp = exp.mdp
    cfg = lambda v: OmegaConf.create({"env": {"prior_scale": 2.0, "q_init_scale": v}})  # noqa: E731
    assert q_init_scale(cfg("prior"), mdp.gamma) == 2.0 and q_init_scale(cfg(3.5), mdp.gamma) == 3.5
    assert q_init_scale(cfg("horizon"), 0.5) == pytest.approx(4.0)
    encoder = QVIRLEncoder.tabular(mdp.num_states, mdp.num_actions, embedding_dim=3, generator=torch.Generator().manual_seed(0))
    loss = QVIRLLoss(encoder, alpha=exp.alpha, gamma=mdp.gamma)
    g = torch.Generator().manual_seed(1)
    q_loc = torch.randn(mdp.num_states, mdp.num_actions, generator=g)
    q_scale = torch.rand(mdp.num_states, mdp.num_actions, generator=g) + 0.5
    emb = torch.randn(mdp.num_states, mdp.num_actions, 3, generator=g)
    eye = torch.eye(mdp.num_states)
    # pair (0, right) twice (to s' 1 and s' 7), pair (1, up) once (terminated)
    s, a, s_next, done = [0, 0, 1], [1, 1, 0], [1, 7, 2], [False, False, True]
    transitions = TensorDict(observation=eye[s], action=torch.tensor(a), next=TensorDict(
        observation=eye[s_next], terminated=torch.tensor(done).unsqueeze(-1), batch_size=[3]), batch_size=[3])
    out = reward_by_visits(loss, q_loc, q_scale, emb, transitions, mdp.gamma)

    def by_hand(i):
        a_next = int(q_loc[s_next[i]].argmax())
        k = float(torch.exp(-0.5 * (emb[s[i], a[i]] - emb[s_next[i], a_next]).pow(2).sum()))
        c = 0.0 if done[i] else mdp.gamma
        sigma, sigma_next = float(q_scale[s[i], a[i]]), float(q_scale[s_next[i], a_next])
        return (sigma**2 - 2 * c * sigma * sigma_next * k + c**2 * sigma_next**2) ** 0.5, k

    (r0, k0), (r1, k1), (r2, k2) = by_hand(0), by_hand(1), by_hand(2)
    pairs, sigma_r, k, sigma_q = out["bins"]["1-2"]  # pair (1, up): one visit
    assert pairs == 1 and sigma_r == pytest.approx(r2, abs=1e-4) and k == pytest.approx(k2, abs=1e-4)
    assert sigma_q == pytest.approx(float(q_scale[1, 0]), abs=1e-4)
    pairs, sigma_r, k, _ = out["bins"]["2-10"]  # pair (0, right): the mean over its two transitions
    assert pairs == 1 and sigma_r == pytest.approx((r0 + r1) / 2, abs=1e-4) and k == pytest.approx((k0 + k1) / 2, abs=1e-4)


def test_perturbed_transitions_follow_the_policy_without_noise(experiment):
    exp = experiment
    policy = exp.mdp.optimal_q().argmax(-1)
    rows = perturbed_transitions(exp.mdp, policy, exp.test_starts, 5, epsilon=0.0, generator=torch.Generator().manual_seed(3))
    s = rows.get("observation").argmax(-1)
    assert torch.equal(rows.get("action"), policy[s])
    assert rows.get(("next", "terminated")).sum().item() == len(exp.test_starts) * 5  # every episode reaches the goal
    noisy = perturbed_transitions(exp.mdp, policy, exp.test_starts, 5, epsilon=1.0, generator=torch.Generator().manual_seed(3))
    s = noisy.get("observation").argmax(-1)
    assert (noisy.get("action") != policy[s]).float().mean().item() > 0.5  # uniform actions: 3 of 4 differ


def test_risk_averse_apprentices_prefer_the_low_variance_action(experiment):
    exp = experiment
    S = exp.mdp.num_states
    q_loc = torch.zeros(S, 4)
    q_loc[:, RIGHT] = 1.0      # right has the higher mean everywhere...
    q_loc[:, UP] = 0.8
    q_scale = torch.full((S, 4), 0.1)
    q_scale[:, RIGHT] = 1.0    # ...and a much larger std: 1 - 1.28 < 0.8 - 0.128
    policies = apprentice_policies(exp, PosteriorTables(q_loc, q_scale), kappa=1.2816)
    assert set(policies) == {"mean_q", "risk_averse_q"}
    assert (policies["mean_q"] == RIGHT).all() and (policies["risk_averse_q"] == UP).all()
    # a reward posterior that is uncertain only on the hazard: the risk-averse plan goes around it
    r_loc = exp.mdp.reward.clone()
    r_loc[exp.hazard] = 0.0
    r_scale = torch.where(exp.hazard, 2.0, 0.01)
    tables = PosteriorTables(q_loc, q_scale, r_loc[:, None].expand(S, 4), r_scale[:, None].expand(S, 4))
    policies = apprentice_policies(exp, tables, kappa=1.2816)
    mean_plan = evaluate_policy(exp, policies["mean_r_plan"], 200, 50, seed=0)
    risk_plan = evaluate_policy(exp, policies["risk_averse_r_plan"], 200, 50, seed=0)
    assert mean_plan["hazard_rate"] > 0.9          # hazard at reward 0 is the short cut
    assert risk_plan["hazard_rate"] < 0.15         # only slips
    assert set(risk_plan["per_start"]) == {str(exp.cell(s)) for s in exp.test_starts}
    assert risk_plan["episodes"] == 200 * len(exp.test_starts)


def test_uncertainty_diagnostics_and_seed_summary(experiment):
    exp = experiment
    S = exp.mdp.num_states
    q_loc = torch.arange(4.0).expand(S, 4).clone()
    q_scale = torch.where(exp.hazard, 3.0, 1.0)[:, None].expand(S, 4).clone()
    q_scale[:, 0] += 0.5
    d = uncertainty_diagnostics(exp, PosteriorTables(q_loc, q_scale))
    assert d["hazard"]["sigma_q"] == pytest.approx(3.0) and d["demonstrated"]["sigma_q"] == pytest.approx(1.0)
    assert d["hazard"]["cells"] == 9
    assert d["sigma_over_mu_action_range_median"] == pytest.approx(0.5 / 3.0, rel=1e-3)
    per_seed = [{"apprentices": {"m": {"a": {"hazard_rate": h, "return": r}}}} for h, r in ((0.1, 1.0), (0.3, 3.0))]
    summary = summarise_seeds(per_seed)["m"]["a"]
    assert summary["hazard_rate"]["mean"] == pytest.approx(0.2) and summary["return"]["std"] == pytest.approx(1.4142, rel=1e-3)


def test_tables_round_trip_through_the_result_json(tmp_path):
    g = torch.Generator().manual_seed(0)
    t = PosteriorTables(torch.randn(5, 4, generator=g), torch.rand(5, 4, generator=g), torch.randn(5, 4, generator=g),
                        torch.rand(5, 4, generator=g))
    path = tmp_path / "risk_ladder_exact.json"
    path.write_text(json.dumps({"per_seed": [{"seed": 3, "tables": {"full_state_action": tables_to_json(t)}}]}))
    back = load_tables(path)[3]["full_state_action"]
    for key in ("q_loc", "q_scale", "r_loc", "r_scale"):
        torch.testing.assert_close(getattr(back, key), getattr(t, key), atol=5e-5, rtol=0)
    q_only = load_tables(path, q_only=True)[3]["full_state_action"]
    assert q_only.r_loc is None and q_only.r_scale is None and q_only.q_loc.shape == (5, 4)
    assert load_tables(tmp_path / "missing.json") is None


@pytest.mark.slow
@pytest.mark.parametrize("rung", ["exact", "unknown_dynamics"])
def test_risk_ladder_recipe_tiny(rung, tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    methods = "[nuts_state,full_state,meanfield_state_action]" if rung == "exact" else "[meanfield_state_action]"
    common = ["seeds=[0,1]", "nuts.num_samples=10", "nuts.num_chains=1", "nuts.warmup_steps=10", "nuts.max_tree_depth=3",
              "qvirl.iterations=30", "online.collect_every=10", "eval.episodes_per_start=10", f"results_dir={tmp_path}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if rung == "unknown_dynamics":  # the exact rung's tables first: the maps are drawn beside them
        below = subprocess.run([python, "recipes/risk_ladder.py", "rung=exact", "methods.exact=[meanfield_state_action]",
                                *common], cwd=ROOT, capture_output=True, text=True, timeout=1200, env=env)
        assert below.returncode == 0, below.stdout[-3000:] + below.stderr[-3000:]
        visited = subprocess.run([python, "recipes/risk_ladder.py", f"rung={rung}", f"methods.{rung}={methods}",
                                  "online.kl_set=visited_pairs", *common[:-1], f"results_dir={tmp_path / 'visited'}"],
                                 cwd=ROOT, capture_output=True, text=True, timeout=1200, env=env)
        assert visited.returncode == 0, visited.stdout[-3000:] + visited.stderr[-3000:]
        diag = json.loads((tmp_path / "visited" / f"risk_ladder_{rung}.json").read_text())["per_seed"][0]["diagnostics"]
        assert diag["meanfield_state_action"]["kl_set"] == "visited_pairs"
    cmd = [python, "recipes/risk_ladder.py", f"rung={rung}", f"methods.{rung}={methods}", *common]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads((tmp_path / f"risk_ladder_{rung}.json").read_text())
    for entry in out["per_seed"]:
        assert set(entry["tables"]) == set(out["config"]["methods"][rung])
        assert len(entry["tables"]["meanfield_state_action"]["q_scale"]) == 49
    if rung == "unknown_dynamics":
        d = out["per_seed"][0]["diagnostics"]["meanfield_state_action"]
        assert d["kl_set"] == "replay" and d["online_transitions"] > 0
        assert d["visited_state_actions"] > d["expert_state_actions"]  # the perturbed apprentice's rows joined
    assert out["rung"] == rung and out["kappa"] == pytest.approx(1.2816, abs=1e-4)
    assert {"commit", "date", "torch"} <= set(out["provenance"])
    assert [e["seed"] for e in out["per_seed"]] == [0, 1]
    apprentices = {"mean_q", "risk_averse_q"} | ({"mean_r_plan", "risk_averse_r_plan"} if rung == "exact" else set())
    for method in out["config"]["methods"][rung]:
        assert set(out["summary"][method]) == apprentices
        for slot in out["summary"][method].values():
            assert len(slot["hazard_rate"]["per_seed"]) == 2 and 0.0 <= slot["hazard_rate"]["mean"] <= 1.0
    assert out["summary"]["true_reward"]["optimal"]["hazard_rate"]["mean"] < 0.2
    for seed in (0, 1):
        assert (tmp_path / f"risk_ladder_{rung}_seed{seed}.png").stat().st_size > 10_000
    assert "| rung | method | apprentice |" in proc.stdout


def test_risk_ladder_function_approximation_tiny(tmp_path):
    """One seed of the MLP rung, its maps drawn beside a result JSON of the rung below found by compare_with=auto."""
    g = torch.Generator().manual_seed(0)
    below = PosteriorTables(torch.randn(49, 4, generator=g), torch.rand(49, 4, generator=g))
    (tmp_path / "risk_ladder_unknown_dynamics.json").write_text(json.dumps(
        {"rung": "unknown_dynamics", "per_seed": [{"seed": 0, "tables": {"meanfield_state_action": tables_to_json(below)}}]}))
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    rung = "function_approximation"
    cmd = [python, "recipes/risk_ladder.py", f"rung={rung}", "seeds=[0]", "methods.function_approximation=[meanfield_state_action]",
           "mlp.iterations=20", "mlp.num_cells=[16]", "online.collect_every=10", "eval.episodes_per_start=5",
           f"results_dir={tmp_path}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads((tmp_path / f"risk_ladder_{rung}.json").read_text())
    assert out["rung"] == rung and [e["seed"] for e in out["per_seed"]] == [0]
    table = out["per_seed"][0]["tables"]["meanfield_state_action"]
    assert len(table["q_loc"]) == 49 and len(table["q_loc"][0]) == 4
    d = out["per_seed"][0]["diagnostics"]["meanfield_state_action"]
    assert d["kl_set"] == "replay" and d["online_transitions"] > 0
    assert d["visited_state_actions"] > d["expert_state_actions"]
    assert list(d["final"]) == ["iteration", "loss", "loss_kl", "expert_accuracy"] and d["final"]["iteration"] == 19
    assert set(out["summary"]["meanfield_state_action"]) == {"mean_q", "risk_averse_q"}
    assert out["per_seed"][0]["apprentices"]["meanfield_state_action"]["mean_q"]["episodes"] == 5 * 3  # 3 test starts
    assert (tmp_path / f"risk_ladder_{rung}_seed0.png").stat().st_size > 10_000
    alone = subprocess.run([*cmd[:-1], f"results_dir={tmp_path / 'alone'}", "compare_with=none"], cwd=ROOT,
                           capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert alone.returncode == 0, alone.stdout[-3000:] + alone.stderr[-3000:]
    # the same numbers without the rung below; its map has one method's row instead of two
    assert json.loads((tmp_path / "alone" / f"risk_ladder_{rung}.json").read_text())["summary"] == out["summary"]
    from matplotlib.image import imread

    beside = imread(tmp_path / f"risk_ladder_{rung}_seed0.png").shape[0]
    assert beside > 1.5 * imread(tmp_path / "alone" / f"risk_ladder_{rung}_seed0.png").shape[0]


def test_risk_ladder_continuous_control_tiny(tmp_path):
    """One seed of the point-mass rung at a few iterations: demonstrations, online collection, the candidate and
    policy apprentices and the expert evaluated from the test starts, the figure."""
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    rung = "continuous_control"
    cmd = [python, "recipes/risk_ladder.py", f"rung={rung}", "seeds=[0]", "methods.continuous_control=[meanfield_state_action]",
           "continuous_control.iterations=20", "continuous_control.collect_every=10", "continuous_control.frames_per_collect=30",
           "continuous_control.num_cells=[16]", "continuous_control.num_contrast_actions=8", "continuous_control.num_candidates=8",
           "continuous_control.eval_episodes_per_start=4", "continuous_control.trajectories_drawn=2",
           "continuous_control.policies=true", f"results_dir={tmp_path}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads((tmp_path / f"risk_ladder_{rung}.json").read_text())
    assert out["rung"] == rung and [e["seed"] for e in out["per_seed"]] == [0]
    entry = out["per_seed"][0]
    assert entry["demonstrations"]["num_trajectories"] == 2 * 4                     # runs_per_start x expert starts
    d = entry["diagnostics"]["meanfield_state_action"]
    assert d["online_transitions"] == 2 * 30 and d["final"]["iteration"] == 19
    assert {"expert_accuracy", "log_likelihood"} <= set(d["final"]) and len(d["actions"]["mean_q"]) == 49
    assert set(d["uncertainty"]["risk_averse_q"]) == {"hazard", "demonstrated", "unvisited_safe"}
    assert set(out["summary"]["meanfield_state_action"]) == {"mean_q", "risk_averse_q", "mean_policy", "risk_averse_policy"}
    assert out["summary"]["expert"]["path_follower"]["hazard_rate"]["mean"] < 0.2
    stats = entry["apprentices"]["meanfield_state_action"]["risk_averse_q"]
    assert stats["episodes"] == 4 * 3 and set(stats["per_start"]) == {"(2, 0)", "(3, 0)", "(4, 0)"}
    assert (tmp_path / f"risk_ladder_{rung}_seed0.png").stat().st_size > 10_000
    assert "| continuous_control | meanfield_state_action | risk_averse_q |" in proc.stdout


def test_the_continuous_control_rung_refuses_a_bad_config_before_any_work(tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    proc = subprocess.run([python, "recipes/risk_ladder.py", "rung=continuous_control", "continuous_control.num_candidates=0",
                           "continuous_control.collect_starts=anywhere", "continuous_control.slip_std=-1",
                           "methods.continuous_control=[nuts_state]", f"results_dir={tmp_path}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    text = proc.stdout + proc.stderr
    for message in ("continuous_control.num_candidates=0", "continuous_control.collect_starts='anywhere': must be one of",
                    "continuous_control.slip_std=-1", "methods.continuous_control[0]='nuts_state': must be one of"):
        assert message in text, message
    assert not list(tmp_path.iterdir())  # nothing was written


def _config(*overrides):
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "risk_ladder.yaml")
    cfg.pop("defaults", None)
    cfg.pop("hydra", None)
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))


def test_the_committed_config_passes(monkeypatch):
    from risk_ladder_utils import check_config

    monkeypatch.chdir(ROOT)
    check_config(_config())
    check_config(_config("rung=unknown_dynamics", "online.kl_set=visited_pairs"))
    check_config(_config("rung=function_approximation"))
    check_config(_config("rung=continuous_control"))


def test_a_bad_config_is_refused_with_every_problem_at_once(tmp_path, monkeypatch):
    from risk_ladder_utils import check_config
    from torchrl_qvirl.trainers.config_check import ConfigError

    monkeypatch.chdir(ROOT)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    bad = {
        "rung=tabular": "rung='tabular': must be one of ['exact', 'unknown_dynamics', 'function_approximation', 'continuous_control']",
        "quantile=0.9": "quantile=0.9: must be in (0, 0.5)",
        "methods.exact=[nuts_state,bogus]": "methods.exact[1]='bogus': must be one of",
        "methods.unknown_dynamics=[nuts_state]": "methods.unknown_dynamics[0]='nuts_state': must be one of",
        "methods.function_approximation=[nuts_state]": "methods.function_approximation[0]='nuts_state': must be one of",
        "mlp.lr=-0.001": "mlp.lr=-0.001: must be in (0, inf]",
        "mlp.num_cells=[64,0]": "mlp.num_cells[1]=0",
        "mlp.embedding_dim=0": "mlp.embedding_dim=0",
        "mlp.iterations=1.5": "mlp.iterations=1.5: must be an integer",
        "seeds=[0,-1]": "seeds[1]=-1",
        "env.prior_scale=0": "env.prior_scale=0: must be in (0, inf]",
        "env.q_init_scale=wide": "env.q_init_scale='wide': must be prior, horizon or a positive finite number",
        "online.kl_set=everything": "online.kl_set='everything': must be one of ['replay', 'visited_pairs']",
        "online.expert_kl_proportion=0": "online.expert_kl_proportion=0: must be in (0, 1]",
        "online.epsilon=1.5": "online.epsilon=1.5",
        "eval.episodes_per_start=0": "eval.episodes_per_start=0",
        f"results_dir={a_file}": "results_dir=",
        f"compare_with={tmp_path}/nothing.json": "compare_with=",
    }
    with pytest.raises(ConfigError) as err:
        check_config(_config(*bad))
    text = str(err.value)
    assert f"{len(bad)} config problem(s), nothing was run" in text
    for message in bad.values():
        assert message in text, message


def test_the_recipe_refuses_a_bad_config_before_any_work(tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    proc = subprocess.run([python, "recipes/risk_ladder.py", "rung=exact", "quantile=0.9", f"results_dir={tmp_path}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "quantile=0.9: must be in (0, 0.5)" in proc.stdout + proc.stderr
    assert not list(tmp_path.iterdir())  # nothing was written


def test_the_function_approximation_rung_refuses_a_bad_mlp_config_before_any_work(tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    proc = subprocess.run([python, "recipes/risk_ladder.py", "rung=function_approximation", "mlp.lr=-0.003",
                           f"results_dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "mlp.lr=-0.003: must be in (0, inf]" in proc.stdout + proc.stderr
    assert not list(tmp_path.iterdir())  # nothing was written


def test_exact_qvirl_mean_matches_nuts_within_monte_carlo_error():
    """A tiny known-dynamics case where the posterior is near Gaussian: state 0 stays (action 0) or moves to the
    terminal goal 1 (action 1); the goal's prior N(6, 1) makes 'move' optimal almost surely, so Q is linear in R
    there, and a weak likelihood (α = 0.5, three demonstrated moves) shifts the posterior off the prior. Tabular
    QVIRL (full KL, R(s, a) tied to R(s) with the recipe's tie_scale 0.1) must land on the NUTS mean within 4
    Monte-Carlo standard errors, and that shift must itself be larger than that error (else the check could not
    fail)."""
    from torchrl_qvirl.envs.gridworld import demonstrations_from_runs
    from torchrl_qvirl.envs.tabular import TabularMDP
    from torchrl_qvirl.reference import nuts_reward_posterior
    from torchrl_qvirl.trainers import fit_tabular_qvirl

    transition = torch.zeros(2, 2, 2)
    transition[0, 0, 0] = transition[0, 1, 1] = transition[1, :, 1] = 1.0
    terminal = torch.tensor([False, True])
    gamma, alpha = 0.5, 0.5
    mdp = TabularMDP(transition, reward=torch.zeros(2), terminal=terminal, gamma=gamma)
    demos = demonstrations_from_runs(mdp, [[(0, 1, 1), (1, 0, 1)]] * 3)
    prior_loc, prior_scale = torch.tensor([0.0, 6.0]), torch.ones(2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        samples = nuts_reward_posterior(transition, terminal, gamma, demos.get("observation").argmax(-1),
                                        demos.get("action"), prior_loc, prior_scale, alpha=alpha, num_samples=1500,
                                        warmup_steps=300, seed=0)
        fit = fit_tabular_qvirl(transition, terminal, gamma, demos, prior_loc, prior_scale, alpha=alpha, kl="full",
                                reward_parameterization="state", tie_scale=0.1, iterations=1500, lr=0.05, seed=0,
                                log_every=1500)
    finally:
        torch.set_num_threads(threads)
    reward = samples["reward"]                                     # [K, 2]
    nuts_mean = reward.mean(0)
    standard_error = reward.std(0) / samples["ess"].sqrt()
    assert float(samples["r_hat"].max()) < 1.05 and int(samples["divergences"]) == 0
    assert (((nuts_mean - prior_loc.double()).abs()) > 4 * standard_error).any()   # the likelihood moved it
    qvirl_mean = fit.reward_sa_loc[:, 1].double()                  # R(s, move) = R(s) + tie noise
    assert ((qvirl_mean - nuts_mean).abs() < 4 * standard_error).all(), (qvirl_mean, nuts_mean, standard_error)
