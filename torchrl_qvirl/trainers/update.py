"""The training step shared by every loop: sum the ``loss_*`` terms, one backward, one optimiser step,
optionally compiled as a whole (forward, backward and Adam) the way TorchRL's sota-implementations
expose ``compile=``."""
from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

__all__ = ["sum_losses", "make_update"]


def sum_losses(out) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a loss module's output (TorchRL's convention); entries with a
    batch dimension (a vmapped ensemble's ``[K]`` losses) are summed too."""
    terms = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")]
    if not terms:
        raise KeyError(f"the loss output has no 'loss_*' entries: {list(out.keys())}")
    return sum(t.sum() for t in terms)


def make_update(
    loss: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    extra_losses: Mapping[str, torch.nn.Module] | None = None,
    compile: bool = False,
    compile_mode: str | None = None,
) -> Callable[[TensorDictBase], tuple[TensorDictBase, dict]]:
    """``update(batch) -> (out, extra_outs)``: ``loss(batch)`` plus every ``extra_losses[name](batch)``,
    one backward of their summed ``loss_*`` terms and one ``optimizer.step()``.

    ``compile=True`` wraps the whole update in :func:`torch.compile` (``compile_mode`` as TorchRL's
    sota configs: ``None``/``"default"``, ``"reduce-overhead"``, ``"max-autotune"``); the first call
    compiles (tens of seconds on CPU), later calls reuse the graph while shapes stay fixed.
    """
    extra_losses = dict(extra_losses or {})

    def update(batch: TensorDictBase):
        out = loss(batch)
        extra = {name: module(batch) for name, module in extra_losses.items()}
        total = sum_losses(out)
        for e in extra.values():
            total = total + sum_losses(e)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        return out, extra  # the graph is freed by backward(); callers read .item() at log steps only

    if compile:
        return torch.compile(update, mode=compile_mode)
    return update
