"""Modules: the Q-posterior encoder, kernels and apprentice actors."""
from torchrl_qvirl.modules.actor import QVIRLActor, RiskAverseSelector, risk_coefficient
from torchrl_qvirl.modules.encoder import QPosteriorMLP, QVIRLEncoder, TabularQPosterior
from torchrl_qvirl.modules.kernels import RBFKernel
from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = [
    "InputStandardizer",
    "QPosteriorMLP",
    "QVIRLActor",
    "QVIRLEncoder",
    "RBFKernel",
    "RiskAverseSelector",
    "TabularQPosterior",
    "risk_coefficient",
]

from torchrl_qvirl.modules.actor import ContinuousQVIRLActor, DiscreteQVIRLActor  # noqa: E402
from torchrl_qvirl.modules.distributions import (  # noqa: E402
    THOMPSON_NUGGET,
    OneHotQPosteriorThompson,
    QPosteriorThompson,
)

__all__ += [
    "ContinuousQVIRLActor",
    "DiscreteQVIRLActor",
    "OneHotQPosteriorThompson",
    "QPosteriorThompson",
    "THOMPSON_NUGGET",
]
