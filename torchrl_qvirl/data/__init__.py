"""Demonstrations (validated pools, rollouts, the Safety experts' cached pools), replay buffers, and reward
labels of offline datasets."""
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
from torchrl_qvirl.data.relabelled_replay import RelabelledReplay
from torchrl_qvirl.data.replay_state import FilledReplayState
from torchrl_qvirl.data.reward_labels import (
    label_rewards,
    load_reward_labels,
    return_range_scale,
    save_reward_labels,
    top_return_trajectories,
    trajectory_returns,
)
from torchrl_qvirl.data.rollouts import collect_demonstrations

__all__ = [
    "NPZ_KEYS",
    "REQUIRED_KEYS",
    "SOURCES",
    "DemonstrationError",
    "FilledReplayState",
    "MemberReplay",
    "QVIRLReplay",
    "RelabelledReplay",
    "collect_demonstrations",
    "concat_rollouts",
    "label_rewards",
    "load_demonstrations",
    "load_reward_labels",
    "return_range_scale",
    "sample_trajectories",
    "save_demonstrations",
    "save_reward_labels",
    "top_return_trajectories",
    "trajectory_ids",
    "trajectory_returns",
    "transitions_to_pool",
    "validate_demonstrations",
]
