"""Demonstrations and replay buffers."""
from torchrl_qvirl.data.demonstrations import (
    NPZ_KEYS,
    REQUIRED_KEYS,
    DemonstrationError,
    concat_rollouts,
    load_demonstrations,
    sample_trajectories,
    save_demonstrations,
    trajectory_ids,
    validate_demonstrations,
)
from torchrl_qvirl.data.replay import SOURCES, QVIRLReplay

__all__ = [
    "NPZ_KEYS",
    "REQUIRED_KEYS",
    "SOURCES",
    "DemonstrationError",
    "QVIRLReplay",
    "concat_rollouts",
    "load_demonstrations",
    "sample_trajectories",
    "save_demonstrations",
    "trajectory_ids",
    "validate_demonstrations",
]
