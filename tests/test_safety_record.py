"""The Safety tables: seeds pooled as Table 3 does, and the risk-averse goal of the Safety study."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from torchrl_qvirl.paper import comparison_markdown, pool_seeds, risk_averse_goal


def _row(reward, cost, sem=0.5):
    return {"mean_reward": reward, "sem_reward": sem, "mean_cost": cost, "sem_cost": sem}


def test_pool_seeds_takes_the_mean_and_the_standard_error_across_seeds():
    pooled = pool_seeds([{"BC": _row(1.0, 10.0)}, {"BC": _row(2.0, 30.0)}, {"BC": _row(6.0, 20.0)}])["BC"]
    assert pooled["num_seeds"] == 3
    assert pooled["mean_reward"] == pytest.approx(3.0)
    # sample std of (1, 2, 6) is sqrt(7), s.e. sqrt(7 / 3)
    assert pooled["sem_reward"] == pytest.approx(math.sqrt(7 / 3))
    assert pooled["mean_cost"] == pytest.approx(20.0)
    assert pooled["sem_cost"] == pytest.approx(math.sqrt(100 / 3))


def test_pool_seeds_keeps_one_seed_as_it_is_and_loses_no_method():
    assert pool_seeds([{"BC": _row(1.0, 2.0, sem=0.3)}])["BC"] == dict(_row(1.0, 2.0, sem=0.3), num_seeds=1)
    pooled = pool_seeds([{"BC": _row(1.0, 2.0)}, {"BC": _row(3.0, 2.0), "AVRIL": _row(5.0, 7.0)}])
    assert list(pooled) == ["BC", "AVRIL"]
    assert pooled["AVRIL"]["num_seeds"] == 1 and pooled["AVRIL"]["mean_reward"] == 5.0
    with pytest.raises(ValueError, match="no tables"):
        pool_seeds([])


@pytest.mark.parametrize("ra, met", [((18.0, 30.0), True),    # half the cost at 90 % of the reward
                                     ((18.0, 31.0), False),   # cost above half
                                     ((16.0, 10.0), False)])  # cheap but 80 % of the reward
def test_risk_averse_goal_is_half_the_cost_at_85_percent_of_the_reward(ra, met):
    goal = risk_averse_goal({"QVIRL-mean": _row(20.0, 60.0), "QVIRL-RA": _row(*ra)})
    assert goal["met"] is met
    assert goal["cost_ratio"] == pytest.approx(ra[1] / 60.0)
    assert goal["reward_ratio"] == pytest.approx(ra[0] / 20.0)


def test_comparison_table_sets_ours_beside_the_paper_and_states_the_goal():
    text = comparison_markdown({"SafetyCarGoal1-v0": {"QVIRL-mean": _row(20.0, 60.0), "QVIRL-RA": _row(18.0, 30.0)}})
    assert "| SafetyCarGoal1-v0 | QVIRL-mean | 20.00 ± 0.50 | 60.00 ± 0.50 | 6.2 ± 2.1 | 24.6 ± 7.5 |" in text
    assert "| SafetyCarGoal1-v0 | 0.50 | 0.90 | met |" in text


def test_ensemble_decision_table_averages_independent_ensembles(tmp_path):
    """scripts/make_safety_ensemble_table.py: each ensemble against its members' single runs, mean over ensembles."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("decision", Path(__file__).resolve().parents[1] / "scripts" / "make_safety_ensemble_table.py")
    decision = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(decision)

    def row(r, c):
        return {"mean_reward": r, "mean_cost": c}

    task = "SafetyPointGoal1-v0"
    for seed in range(4):
        table = {"QVIRL-mean": row(10.0 + seed, 50.0), "QVIRL-RA": row(9.0, 40.0), "BC": row(20.0 + seed, 30.0)}
        name = f"safety_{task}" + (f"_seed{seed}" if seed else "")
        (tmp_path / f"{name}.json").write_text(json.dumps({"task": task, "seed": seed, "table": table}))
    (tmp_path / "a.json").write_text(json.dumps({"task": task, "seeds": [0, 1], "table": {
        "ensemble-mean": row(24.0, 60.0), "ensemble-RA": row(22.0, 20.0)}}))
    (tmp_path / "a_bc.json").write_text(json.dumps({"task": task, "seeds": [0, 1], "table": {"BC-ensemble": row(25.0, 10.0)}}))
    (tmp_path / "b.json").write_text(json.dumps({"task": task, "seeds": [2, 3], "table": {
        "ensemble-mean": row(20.0, 40.0), "ensemble-RA": row(21.0, 20.0)}}))
    text = decision.main(["--task", task, "--ensembles", *(str(tmp_path / f) for f in ("a.json", "a_bc.json", "b.json")),
                          "--runs", str(tmp_path)])
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("|")}
    assert "24.00 / 60.0 | 20.00 / 40.0 | 22.00 ± 2.00 | 50.0 ± 10.0" in lines["ensemble mean (κ = 0)"]
    assert "20.50 / 30.0 | 22.50 / 30.0 | 21.50 ± 1.00" in lines["single BC (group mean)"]
    assert "25.00 / 10.0 | – |" in lines["BC-ensemble (mean action)"]
    assert "22.00 vs 21.50, met (over 2 ensembles)" in text
    assert "cost ratio 0.40, reward ratio 0.98, met" in text
    # a recipes/safety_online.py ensemble.members=2 results file is the ensemble of its members' seeds
    (tmp_path / "recipe.json").write_text(json.dumps({"task": task, "seed": 1, "members": [{"seed": 2}, {"seed": 3}], "table": {
        "QVIRL-mean": row(30.0, 10.0), "QVIRL-RA": row(29.0, 5.0), "BC": row(0.0, 0.0), "BC-ensemble": row(26.0, 12.0)}}))
    text = decision.main(["--task", task, "--ensembles", str(tmp_path / "a.json"), str(tmp_path / "recipe.json"),
                          "--runs", str(tmp_path)])
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("|")}
    assert "24.00 / 60.0 | 30.00 / 10.0 | 27.00 ± 3.00" in lines["ensemble mean (κ = 0)"]
    assert "– | 26.00 / 12.0 |" in lines["BC-ensemble (mean action)"]
    assert "22.50 / 30.0 |" in lines["single BC (group mean)"]  # the members' own BC, not the file's BC row
    with pytest.raises(ValueError, match=r"no single run of seeds \[4, 5\]"):
        (tmp_path / "c.json").write_text(json.dumps({"task": task, "seeds": [4, 5], "table": {}}))
        decision.main(["--task", task, "--ensembles", str(tmp_path / "c.json"), "--runs", str(tmp_path)])
