"""Environments: classic control, Safety Gymnasium, a tabular MDP env and the paper's 3x3 gridworlds (appendix D), the hazard gridworld and its point-mass version,
the learned reward as a transform (:class:`QVIRLReward`) and SEABO's search-based reward beside it (:class:`SEABOReward`). Planning on known dynamics is in :mod:`torchrl_qvirl.planning`."""

from torchrl_qvirl.envs.classic_control import (
    CLASSIC_CONTROL_ENVS,
    ClassicControlSpec,
    check_classic_env_name,
    make_classic_env,
)
from torchrl_qvirl.envs.gridworld import (
    GridworldExperiment,
    gridworld_d1,
    gridworld_d2,
    gridworld_experiment,
    gridworld_transition,
)
from torchrl_qvirl.envs.action_box import ActionBox
from torchrl_qvirl.envs.hazard_gridworld import HazardGridworldExperiment, hazard_gridworld
from torchrl_qvirl.envs.point_mass_hazard import PointMassHazardEnv, make_point_mass_hazard_env, simulate_point_mass
from torchrl_qvirl.envs.qvirl_reward import QVIRLReward
from torchrl_qvirl.envs.seabo_reward import SEABOReward
from torchrl_qvirl.envs.simulated_contrasts import SimulatedContrastActions
from torchrl_qvirl.envs.tabular import TabularEnv, TabularMDP

__all__ = [
    "ActionBox",
    "CLASSIC_CONTROL_ENVS",
    "ClassicControlSpec",
    "check_classic_env_name",
    "make_classic_env",
    "QVIRLReward",
    "SEABOReward",
    "SimulatedContrastActions",
    "TabularEnv",
    "GridworldExperiment",
    "gridworld_d1",
    "gridworld_d2",
    "gridworld_experiment",
    "gridworld_transition",
    "HazardGridworldExperiment", "hazard_gridworld",
    "PointMassHazardEnv", "make_point_mass_hazard_env", "simulate_point_mass",
    "TabularMDP",
]
