"""Pure tensor functions of QVIRL: likelihood (Eq. 9), reward moments (Lemma 1), KL terms (Eq. 10)."""
from torchrl_qvirl.functional.checks import ALPHA_MAX, NonFiniteValueError, set_value_checks
from torchrl_qvirl.functional.kl import CHOLESKY_JITTER, gaussian_kl, gaussian_kl_full
from torchrl_qvirl.functional.likelihood import PROBIT_CONSTANT, meanfield_log_prob, meanfield_log_prob_at
from torchrl_qvirl.functional.reward import (
    VARIANCE_EPS,
    greedy_next_index,
    reward_moments,
    tabular_reward_moments,
    transition_reward_covariance,
)

__all__ = [
    "ALPHA_MAX",
    "CHOLESKY_JITTER",
    "NonFiniteValueError",
    "PROBIT_CONSTANT",
    "VARIANCE_EPS",
    "gaussian_kl",
    "gaussian_kl_full",
    "greedy_next_index",
    "meanfield_log_prob",
    "meanfield_log_prob_at",
    "reward_moments",
    "set_value_checks",
    "tabular_reward_moments",
    "transition_reward_covariance",
]
