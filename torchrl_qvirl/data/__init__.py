"""Demonstrations (validated pools, rollouts, the Safety experts' cached pools) and replay buffers."""
from torchrl_qvirl.data.demonstrations import (
    NPZ_KEYS,
    REQUIRED_KEYS,
    DemonstrationError,
    concat_rollouts,
    load_demonstrations,
    sample_trajectories,
    save_demonstrations,
    trajectory_ids,
    transitions_to_pool,
    validate_demonstrations,
)
from torchrl_qvirl.data.member_replay import MemberReplay
from torchrl_qvirl.data.replay import SOURCES, QVIRLReplay
from torchrl_qvirl.data.replay_state import FilledReplayState
from torchrl_qvirl.data.rollouts import collect_demonstrations

__all__ = [
    "NPZ_KEYS",
    "REQUIRED_KEYS",
    "SOURCES",
    "DemonstrationError",
    "FilledReplayState",
    "MemberReplay",
    "QVIRLReplay",
    "collect_demonstrations",
    "concat_rollouts",
    "load_demonstrations",
    "sample_trajectories",
    "save_demonstrations",
    "trajectory_ids",
    "transitions_to_pool",
    "validate_demonstrations",
]
