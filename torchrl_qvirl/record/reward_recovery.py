"""How well a learned reward recovers the true one on an offline dataset: rank correlations per
transition and per trajectory return (an IRL figure that does not depend on the policy learner)."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_qvirl.data.reward_labels import trajectory_returns

__all__ = ["spearman", "reward_recovery"]


def spearman(x, y) -> float:
    """Spearman's rank correlation of two ``[N]`` samples (ties take their average rank); NaN when
    either sample is constant."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    if x.size != y.size or x.size < 2:
        raise ValueError(f"spearman needs two samples of one size >= 2, got {x.size} and {y.size}")
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def reward_recovery(dataset: TensorDictBase, labels: torch.Tensor, true_rewards: torch.Tensor | None = None) -> dict:
    """``{"transition_spearman", "return_spearman", "trajectories"}``: Spearman's ρ of ``labels [N]``
    with the true rewards (default the dataset's ``("next", "reward")``) over the transitions, and of
    the trajectory returns under each (trajectories as ``traj_id``)."""
    true_rewards = dataset.get(("next", "reward")).reshape(-1) if true_rewards is None else true_rewards
    _, learned = trajectory_returns(dataset, labels)
    _, true = trajectory_returns(dataset, true_rewards)
    return {"transition_spearman": spearman(labels, true_rewards),
            "return_spearman": spearman(learned, true) if learned.numel() > 1 else float("nan"),
            "trajectories": int(learned.numel())}
