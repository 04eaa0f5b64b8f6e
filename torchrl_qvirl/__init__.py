"""torchrl-qvirl: Q-based Variational Bayesian IRL (QVIRL) as TorchRL components."""
from torchrl_qvirl._dependency_notices import drop_unused_notices

drop_unused_notices()  # before anything imports gymnasium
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
    RewardPosteriorNetwork,
    RiskAverseSelector,
    TabularQPosterior,
    make_posterior_policy,
    risk_coefficient,
)
from torchrl_qvirl.objectives import ContrastActions, PosteriorPolicyLoss, QVIRLLoss, RewardDistillationLoss
from torchrl_qvirl.serialization import ModelSpecError, load_model, save_model

__version__ = "0.1.0"

__all__ = [
    "THOMPSON_NUGGET",
    "ContinuousQVIRLActor",
    "ContrastActions",
    "DiscreteQVIRLActor",
    "InputStandardizer",
    "ModelSpecError",
    "OneHotQPosteriorThompson",
    "PosteriorPolicyLoss",
    "QPosteriorMLP",
    "QPosteriorThompson",
    "QVIRLActor",
    "QVIRLEncoder",
    "QVIRLLoss",
    "RBFKernel",
    "RewardDistillationLoss",
    "RewardPosteriorNetwork",
    "RiskAverseSelector",
    "TabularQPosterior",
    "functional",
    "load_model",
    "make_posterior_policy",
    "risk_coefficient",
    "save_model",
]
