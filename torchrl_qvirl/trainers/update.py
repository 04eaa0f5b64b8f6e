"""The training step shared by every loop: sum the ``loss_*`` terms, one backward, one optimiser step,
optionally compiled as a whole (forward, backward and Adam) the way TorchRL's sota-implementations
expose ``compile=``."""
from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

__all__ = ["sum_losses", "make_optimizer", "make_update"]


def sum_losses(out) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a loss module's output (TorchRL's convention); entries with a
    batch dimension (a vmapped ensemble's ``[K]`` losses) are summed too."""
    terms = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")]
    if not terms:
        raise KeyError(f"the loss output has no 'loss_*' entries: {list(out.keys())}")
    return sum(t.sum() for t in terms)


def make_optimizer(loss: torch.nn.Module, extra_losses: Mapping[str, torch.nn.Module] | None = None, *,
                   lr: float = 1e-3, weight_decay: float = 0.0, policy_lr: float = 3e-4) -> torch.optim.Adam:
    """One Adam for :func:`make_update`: ``loss``'s parameters at ``lr`` with ``weight_decay``, each of
    ``extra_losses``' (the apprentice policies' losses) at ``policy_lr`` without weight decay.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.trainers.update import make_optimizer
        >>> optimizer = make_optimizer(torch.nn.Linear(2, 1), {"policy": torch.nn.Linear(2, 2)}, lr=1e-3, weight_decay=1e-3)
        >>> [(g["lr"], g["weight_decay"], len(g["params"])) for g in optimizer.param_groups]
        [(0.001, 0.001, 2), (0.0003, 0.0, 2)]
    """
    groups = [{"params": list(loss.parameters()), "lr": lr, "weight_decay": weight_decay}]
    groups += [{"params": list(p.parameters()), "lr": policy_lr, "weight_decay": 0.0} for p in (extra_losses or {}).values()]
    return torch.optim.Adam(groups)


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

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.trainers import make_optimizer, make_update
        >>> class Quadratic(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.w = torch.nn.Parameter(torch.tensor(2.0))
        ...     def forward(self, batch):
        ...         return TensorDict({"loss_sq": self.w ** 2})
        >>> loss = Quadratic()
        >>> update = make_update(loss, make_optimizer(loss, lr=0.1))
        >>> out, extra = update(TensorDict({}))
        >>> out["loss_sq"].item(), round(loss.w.item(), 2), extra   # the loss before the step, the step taken
        (4.0, 1.9, {})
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
