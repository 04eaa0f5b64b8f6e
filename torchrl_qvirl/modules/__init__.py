"""Modules: the Q-posterior encoder, kernels, its distributions over actions, apprentice actors and the
post-hoc reward network."""
from torchrl_qvirl.modules.actor import (
    ContinuousQVIRLActor,
    DiscreteQVIRLActor,
    QVIRLActor,
    RiskAverseSelector,
    risk_coefficient,
)
from torchrl_qvirl.modules.action_box import action_box_standardizer, resolve_boundary_prob
from torchrl_qvirl.modules.apprentices import candidate_apprentices, policy_apprentices
from torchrl_qvirl.modules.distributions import THOMPSON_NUGGET, OneHotQPosteriorThompson, QPosteriorThompson
from torchrl_qvirl.modules.encoder import QPosteriorMLP, QVIRLEncoder, TabularQPosterior
from torchrl_qvirl.modules.kernels import RBFKernel
from torchrl_qvirl.modules.normalization import InputStandardizer
from torchrl_qvirl.modules.policy import make_posterior_policy
from torchrl_qvirl.modules.reward_network import RewardPosteriorNetwork

__all__ = [
    "THOMPSON_NUGGET",
    "ContinuousQVIRLActor",
    "DiscreteQVIRLActor",
    "InputStandardizer",
    "OneHotQPosteriorThompson",
    "QPosteriorMLP",
    "QPosteriorThompson",
    "QVIRLActor",
    "QVIRLEncoder",
    "RBFKernel",
    "RewardPosteriorNetwork",
    "RiskAverseSelector",
    "TabularQPosterior",
    "action_box_standardizer",
    "candidate_apprentices",
    "make_posterior_policy",
    "policy_apprentices",
    "resolve_boundary_prob",
    "risk_coefficient",
]
