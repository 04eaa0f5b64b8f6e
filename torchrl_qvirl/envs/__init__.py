"""Tabular MDP utilities and the paper's 3x3 gridworld environments (appendix D)."""

from torchrl_qvirl.envs.classic_control import (
    CLASSIC_CONTROL_ENVS,
    ClassicControlSpec,
    check_classic_env_name,
    make_classic_env,
)
from torchrl_qvirl.envs.gridworld import (
    GridworldEnv,
    GridworldExperiment,
    gridworld_d1,
    gridworld_d2,
    gridworld_experiment,
    gridworld_transition,
)
from torchrl_qvirl.envs.tabular import (
    TabularMDP,
    boltzmann_log_likelihood,
    greedy_policy,
    value_iteration,
)

__all__ = [
    "CLASSIC_CONTROL_ENVS",
    "ClassicControlSpec",
    "check_classic_env_name",
    "make_classic_env",
    "GridworldEnv",
    "GridworldExperiment",
    "gridworld_d1",
    "gridworld_d2",
    "gridworld_experiment",
    "gridworld_transition",
    "TabularMDP",
    "value_iteration",
    "boltzmann_log_likelihood",
    "greedy_policy",
]
