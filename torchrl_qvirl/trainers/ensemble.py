"""Many seeds of one loss in one process: the training step as a function of (parameters, batch),
vectorised over a leading seed dimension with :func:`torch.vmap`."""
from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

__all__ = ["VmappedLoss", "functional_loss"]


def functional_loss(loss_module: nn.Module):
    """``f(params, batch) -> TensorDict`` calling ``loss_module`` with ``params`` swapped in
    (``params`` as from ``TensorDict.from_module(loss_module)``): a pure function of (parameters,
    batch) that can be vmapped or compiled."""

    def call(params: TensorDictBase, batch: TensorDictBase) -> TensorDictBase:
        with params.to_module(loss_module):
            return loss_module(batch)

    return call


class VmappedLoss(nn.Module):
    """K copies of a loss module (e.g. K seeds) trained together.

    ``params`` stacks the K modules' parameters and buffers (``[K, ...]`` leaves, trainable by any
    elementwise optimiser such as Adam); :meth:`forward` takes a ``[K]``-stacked batch (e.g.
    ``torch.stack([replay_k.sample() for k in ...])``) and returns the ``[K]`` loss TensorDict,
    computed with :func:`torch.vmap` over (parameters, batch). Matches K separate calls.
    """

    def __init__(self, losses: Sequence[nn.Module]):
        super().__init__()
        if len(losses) == 0:
            raise ValueError("VmappedLoss needs at least one loss module")
        types = {type(loss) for loss in losses}
        if len(types) != 1:
            raise ValueError(f"all losses must be of one type, got {sorted(t.__name__ for t in types)}")
        self.num_members = len(losses)
        self.params = TensorDict.from_modules(*losses, as_module=True)
        base = copy.deepcopy(losses[0])
        # the template holds no data of its own: every call swaps in one member's slice
        TensorDict.from_module(base).data.to("meta").to_module(base)
        self._base = [base]  # not a submodule: its (meta) parameters must not be trained
        self._call = torch.vmap(functional_loss(base), (0, 0))

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.batch_size[:1] != (self.num_members,):
            raise ValueError(f"batch must be stacked over the {self.num_members} members, got batch_size={tuple(batch.batch_size)}")
        return self._call(self.params, batch)

    def member(self, index: int) -> nn.Module:
        """A standalone copy of member ``index`` (e.g. to build its actor or save it)."""
        module = copy.deepcopy(self._base[0])
        self.params[index].detach().clone().to_module(module)
        return module
