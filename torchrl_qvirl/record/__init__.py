"""Reports: evaluation, loggers, statistics and figures. The paper's tables and the reproduction's
bookkeeping are :mod:`torchrl_qvirl.paper`."""
from torchrl_qvirl.record.evaluate import evaluate_episodes, evaluate_methods
from torchrl_qvirl.record.experts import count_training_processes, plot_training_curve
from torchrl_qvirl.record.loggers import LOGGER_BACKENDS, ScalarRecorder, make_logger, persistent_run_id
from torchrl_qvirl.record.plots import plot_gridworld_posterior
from torchrl_qvirl.record.stats import mean_and_sem, nested_bootstrap_ci
from torchrl_qvirl.record.merge import merge_results

__all__ = [
    "LOGGER_BACKENDS",
    "ScalarRecorder",
    "count_training_processes",
    "evaluate_episodes",
    "evaluate_methods",
    "make_logger",
    "mean_and_sem",
    "nested_bootstrap_ci",
    "persistent_run_id",
    "plot_gridworld_posterior",
    "plot_training_curve",
    "merge_results",
]
