"""Losses (TorchRL :class:`~torchrl.objectives.LossModule` subclasses)."""
from torchrl_qvirl.objectives.avril import AVRILLoss, add_next_action
from torchrl_qvirl.objectives.bc import BCLoss
from torchrl_qvirl.objectives.contrast_actions import ContrastActions
from torchrl_qvirl.objectives.posterior_policy import PosteriorPolicyLoss
from torchrl_qvirl.objectives.qvirl import QVIRLLoss
from torchrl_qvirl.objectives.reward_distillation import RewardDistillationLoss

__all__ = ["AVRILLoss", "BCLoss", "ContrastActions", "PosteriorPolicyLoss", "QVIRLLoss", "RewardDistillationLoss", "add_next_action"]
