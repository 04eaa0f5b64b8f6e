"""torchrl-qvirl: Q-based Variational Bayesian IRL (QVIRL) as TorchRL components."""
from torchrl_qvirl import functional
from torchrl_qvirl.modules import (
    InputStandardizer,
    QPosteriorMLP,
    QVIRLActor,
    QVIRLEncoder,
    RBFKernel,
    RiskAverseSelector,
    TabularQPosterior,
    risk_coefficient,
)
from torchrl_qvirl.objectives import QVIRLLoss

__version__ = "0.1.0"

__all__ = [
    "InputStandardizer",
    "QPosteriorMLP",
    "QVIRLActor",
    "QVIRLEncoder",
    "QVIRLLoss",
    "RBFKernel",
    "RiskAverseSelector",
    "TabularQPosterior",
    "functional",
    "risk_coefficient",
]

from torchrl_qvirl.modules import (  # noqa: E402
    THOMPSON_NUGGET,
    ContinuousQVIRLActor,
    DiscreteQVIRLActor,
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
