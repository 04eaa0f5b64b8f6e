"""Losses (TorchRL :class:`~torchrl.objectives.LossModule` subclasses)."""
from torchrl_qvirl.objectives.qvirl import QVIRLLoss

__all__ = ["QVIRLLoss"]
