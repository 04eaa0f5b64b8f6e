"""torchrl-qvirl: Q-based Variational Bayesian IRL (QVIRL) as TorchRL components."""
from torchrl_qvirl import functional
from torchrl_qvirl.modules import (
    THOMPSON_NUGGET,
    ContinuousQVIRLActor,
    DiscreteQVIRLActor,
    InputStandardizer,
    OneHotQPosteriorThompson,
    QPosteriorMLP,
    QPosteriorThompson,
    QVIRLActor,
    QVIRLEncoder,
    RBFKernel,
    RiskAverseSelector,
    TabularQPosterior,
    make_posterior_policy,
    risk_coefficient,
)
from torchrl_qvirl.objectives import PosteriorPolicyLoss, QVIRLLoss

__version__ = "0.1.0"

__all__ = [
    "THOMPSON_NUGGET",
    "ContinuousQVIRLActor",
    "DiscreteQVIRLActor",
    "InputStandardizer",
    "OneHotQPosteriorThompson",
    "PosteriorPolicyLoss",
    "QPosteriorMLP",
    "QPosteriorThompson",
    "QVIRLActor",
    "QVIRLEncoder",
    "QVIRLLoss",
    "RBFKernel",
    "RiskAverseSelector",
    "TabularQPosterior",
    "functional",
    "make_posterior_policy",
    "risk_coefficient",
]
