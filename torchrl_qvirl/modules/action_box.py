"""The box of a continuous action spec and uniform candidate actions from it (App. B.3)."""
from __future__ import annotations

import torch

__all__ = ["action_box", "uniform_box_actions"]


def action_box(spec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)``, each ``[act]``, of a ``Bounded`` spec. Actions are vectors (the spec's last
    dim); a batched env's spec ``[*E, act]`` must have the same box in every env and is reduced to it."""
    space = getattr(spec, "space", None)
    if not hasattr(space, "low"):
        raise TypeError(f"continuous actions need a Bounded spec, got {type(spec).__name__}")
    act = space.low.shape[-1:]
    low, high = space.low.reshape(-1, *act), space.high.reshape(-1, *act)
    if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
        raise ValueError("the action spec's bounds differ between envs: candidates need one box")
    return low[0].clone().float(), high[0].clone().float()


def uniform_box_actions(low: torch.Tensor, high: torch.Tensor, batch_shape, num: int,
                        generator: torch.Generator | None = None) -> torch.Tensor:
    """``[*B, num, act]`` actions drawn uniformly from the box [low, high] (``[act]``; App. B.3),
    from ``generator`` (on ``low``'s device) when given, else from the global RNG."""
    u = torch.rand(*batch_shape, num, low.shape[-1], device=low.device, generator=generator)
    return low + (high - low) * u
