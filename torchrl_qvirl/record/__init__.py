"""Reports: evaluation, loggers, statistics and paper-style figures."""
from torchrl_qvirl.record.classic_control import (
    classic_control_markdown,
    plot_classic_control,
    summarise_classic_control,
)
from torchrl_qvirl.record.evaluate import evaluate_episodes, evaluate_methods
from torchrl_qvirl.record.experts import count_training_processes, plot_training_curve
from torchrl_qvirl.record.loggers import LOGGER_BACKENDS, ScalarRecorder, make_logger
from torchrl_qvirl.record.plots import plot_gridworld_posterior
from torchrl_qvirl.record.safety import (
    comparison_markdown,
    plot_safety_table,
    pool_seeds,
    risk_averse_goal,
    safety_table_markdown,
)
from torchrl_qvirl.record.stats import mean_and_sem, nested_bootstrap_ci
from torchrl_qvirl.record.merge import merge_results

__all__ = [
    "LOGGER_BACKENDS",
    "ScalarRecorder",
    "classic_control_markdown",
    "count_training_processes",
    "evaluate_episodes",
    "evaluate_methods",
    "make_logger",
    "mean_and_sem",
    "nested_bootstrap_ci",
    "plot_classic_control",
    "plot_gridworld_posterior",
    "plot_training_curve",
    "comparison_markdown",
    "plot_safety_table",
    "pool_seeds",
    "risk_averse_goal",
    "safety_table_markdown",
    "summarise_classic_control",
    "merge_results",
]
