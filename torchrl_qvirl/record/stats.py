"""Statistics for reports: nested bootstrap intervals (Fig. 2) and standard errors (Table 2)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["nested_bootstrap_ci", "mean_and_sem"]


def nested_bootstrap_ci(
    returns_per_model: Sequence[Sequence[float]],
    level: float = 0.9,
    num_resamples: int = 1000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(mean, low, high) of the mean return with a nested bootstrap interval (Fig. 2):
    the outer loop resamples the trained models, the inner loop the episodes of each model.

    Examples:
        >>> from torchrl_qvirl.record import nested_bootstrap_ci
        >>> mean, low, high = nested_bootstrap_ci([[480.0, 500.0], [490.0, 500.0], [450.0, 470.0]], seed=0)
        >>> mean                                 # the mean over models of each model's mean return
        481.6666666666667
        >>> low <= mean <= high, 450.0 <= low, high <= 500.0
        (True, True, True)
    """
    if not returns_per_model or any(len(r) == 0 for r in returns_per_model):
        raise ValueError("nested_bootstrap_ci needs at least one model, each with at least one episode")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    models = [np.asarray(r, dtype=np.float64) for r in returns_per_model]
    means = np.empty(num_resamples)
    for i in range(num_resamples):
        picked = rng.integers(len(models), size=len(models))
        means[i] = np.mean([rng.choice(models[j], size=len(models[j])).mean() for j in picked])
    grand = float(np.mean([m.mean() for m in models]))
    alpha = (1.0 - level) / 2.0
    return grand, float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def mean_and_sem(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (population std / sqrt(n); 0 for n = 1).

    Examples:
        >>> from torchrl_qvirl.record import mean_and_sem
        >>> mean_and_sem([1.0, 2.0, 3.0])       # std 1 over sqrt(3)
        (2.0, 0.5773502691896258)
        >>> mean_and_sem([4.0])
        (4.0, 0.0)
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_and_sem needs at least one value")
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
