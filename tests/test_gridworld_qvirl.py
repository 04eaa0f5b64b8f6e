"""Tabular QVIRL on the exact gridworlds of App. D (Fig. 3, Fig. 4)."""
import json
from pathlib import Path

import pytest

from torchrl_qvirl.envs import gridworld_d1, gridworld_d2
from torchrl_qvirl.reference import compare_to_reference
from torchrl_qvirl.trainers import fit_tabular_qvirl

ROOT = Path(__file__).resolve().parents[1]
UP, LEFT = 0, 3


def _fit(exp, **kwargs):
    mdp = exp.mdp
    return fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc,
                             exp.prior_scale, alpha=exp.alpha, iterations=20_000, lr=0.1, **kwargs)


@pytest.mark.slow  # 20k full-batch steps (~25 s idle): run by make test-slow / .ci/run
def test_d1_reproduces_the_two_decisions():
    """Mean-reward apprentice cuts through the unknown state 5 (up from 8); mean - 2 std goes around."""
    exp = gridworld_d1()
    fit = _fit(exp, kl="meanfield")
    assert fit.history[-1]["expert_accuracy"] == 1.0
    s = exp.decision_state
    q_mean, q_risk = fit.planned_q(0.0)[s], fit.planned_q(2.0)[s]
    assert int(q_mean.argmax()) == UP, q_mean
    assert int(q_risk.argmax()) == LEFT, q_risk
    # the unknown reward is uncertain, the known ones stay at their tight priors
    r5 = fit.reward_sa_scale[5, UP]
    assert r5 > 3.0 and bool((fit.reward_scale[[0, 1, 3, 4, 6, 7]] < 0.3).all())


@pytest.mark.slow  # 20k full-batch steps with the full KL (~30 s idle)
def test_d2_full_kl_posterior_close_to_the_nuts_reference():
    """D.2 with the prior N(0, 66^2) on every R(s, a) and the full-covariance KL, against Pyro NUTS
    (results/gridworld_reference_d2.json, made by scripts/make_gridworld_reference.py).

    Measured (20k Adam steps): reward at the greedy action within 0.34 reference stds on average
    (max 0.69), std ratio exp(0.23); values within 1.07 stds on average (max 1.51), std ratio
    exp(0.53): the values are biased low and too narrow (Eq. 6 replaces max_a Q by Q at the
    max-mean action, App. E.1). The state_action reference chains mix poorly (r_hat 1.19)."""
    reference = json.loads((ROOT / "results" / "gridworld_reference_d2.json").read_text())
    fit = _fit(gridworld_d2(), kl="full", reward_parameterization="state_action")
    cmp = compare_to_reference(fit.summary(), reference, "state_action")
    assert cmp["reference_parameterization"] == "state_action"
    reward, value = cmp["summary"]["reward_vs_reward"], cmp["summary"]["value_vs_value"]
    assert reward["mean_abs_standardized_error"] < 0.5 and reward["max_abs_standardized_error"] < 1.0, reward
    assert reward["mean_abs_log_scale_ratio"] < 0.4, reward
    assert value["mean_abs_standardized_error"] < 1.3 and value["max_abs_standardized_error"] < 2.0, value
    assert value["mean_abs_log_scale_ratio"] < 0.8, value


def test_tabular_fit_rejects_state_parameterization_with_meanfield_kl():
    exp = gridworld_d2()
    with pytest.raises(ValueError, match="needs kl='full'"):
        fit_tabular_qvirl(exp.mdp.transition, exp.mdp.terminal, 0.8, exp.demonstrations, exp.prior_loc,
                          exp.prior_scale, kl="meanfield", reward_parameterization="state", iterations=1)
