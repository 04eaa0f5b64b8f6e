"""The risk-ladder recipe's pieces (the KL set of the unknown-dynamics rung, the apprentices read from
posterior tables, the evaluation from the test starts) and the recipe itself at tiny sizes."""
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
    evaluate_policy,
    summarise_seeds,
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


@pytest.mark.slow
@pytest.mark.parametrize("rung", ["exact", "unknown_dynamics"])
def test_risk_ladder_recipe_tiny(rung, tmp_path):
    python = str(VENV_PYTHON) if VENV_PYTHON.exists() else sys.executable
    methods = "[nuts_state,full_state,meanfield_state_action]" if rung == "exact" else "[meanfield_state_action]"
    cmd = [python, "recipes/risk_ladder.py", f"rung={rung}", "seeds=[0,1]", f"methods.{rung}={methods}",
           "nuts.num_samples=10", "nuts.warmup_steps=10", "nuts.max_tree_depth=3", "qvirl.iterations=30",
           "online.collect_every=10", "eval.episodes_per_start=10", f"results_dir={tmp_path}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads((tmp_path / f"risk_ladder_{rung}.json").read_text())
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
