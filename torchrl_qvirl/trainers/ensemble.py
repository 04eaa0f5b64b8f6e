"""Many seeds of one loss in one process: the training step as a function of (parameters, batch),
vectorised over a leading seed dimension with :func:`torch.vmap`."""
from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

__all__ = ["VmappedLoss", "functional_loss"]

Randomness = Literal["different", "same", "error"]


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

    Shapes: ``params`` stacks the K modules' parameters and buffers (each leaf ``[K, *leaf_shape]``,
    trainable by any elementwise optimiser such as Adam); :meth:`forward` takes a ``[K, *B]``-stacked
    batch (member k's batch at index k, e.g. ``torch.stack([replay_k.sample() for k in ...])``) and
    returns the ``[K]`` loss TensorDict (``out[key][k]`` is member k's ``loss(batch[k])[key]``),
    computed with :func:`torch.vmap` over (parameters, batch).

    Randomness (``randomness``, passed to :func:`torch.vmap`): losses that draw random numbers
    inside ``forward`` (continuous actions: the uniform contrast / next-state candidate actions of
    :class:`~torchrl_qvirl.QVIRLLoss` and :class:`~torchrl_qvirl.objectives.AVRILLoss`) need a rule
    for the K members' draws.

    * ``"different"`` (default): every random op draws K independent samples, one per member, from
      the global generator (so a run is reproducible under ``torch.manual_seed``). Each member's
      draws have the same distribution as a separate call's and are independent of the other
      members', so member k's output is equal *in distribution* to ``loss_k(batch[k])``; it is not
      the same numbers that a separate call would draw after the same seed (the K members' draws
      come out of one ``[K, ...]`` call).
    * ``"same"``: all members share one draw (common random numbers: lower-variance comparisons
      between members, but correlated members: not independent seeds).
    * ``"error"``: any random op raises (torch.vmap's default).

    Losses without random ops (the discrete QVIRLLoss, AVRILLoss and BCLoss) never consult the rule:
    for them the output matches K separate calls exactly, whatever ``randomness`` is. A QVIRLLoss
    with ``alpha="learn"`` draws its α ~ q(α) in every forward, so it needs ``"different"`` (each
    member its own draw from its own q(α)) or ``"same"`` (one ε shared by the members' α = exp(m_k + s_k ε)).

    vmap also rules out data-dependent Python control flow inside the loss (``if tensor.any():``,
    ``tensor.nonzero()`` on a per-member tensor); such a loss raises a ``RuntimeError`` that names it.
    """

    def __init__(self, losses: Sequence[nn.Module], randomness: Randomness = "different"):
        super().__init__()
        if len(losses) == 0:
            raise ValueError("VmappedLoss needs at least one loss module")
        types = {type(loss) for loss in losses}
        if len(types) != 1:
            raise ValueError(f"all losses must be of one type, got {sorted(t.__name__ for t in types)}")
        if randomness not in ("different", "same", "error"):
            raise ValueError(f"randomness must be 'different', 'same' or 'error', got {randomness!r}")
        self.num_members = len(losses)
        self.randomness = randomness
        self.params = TensorDict.from_modules(*losses, as_module=True)
        base = copy.deepcopy(losses[0])
        self._template = [copy.deepcopy(losses[0])]  # real tensors: member() copies a member's values into them
        # the template holds no data of its own: every call swaps in one member's slice
        TensorDict.from_module(base).data.to("meta").to_module(base)
        self._base = [base]  # not a submodule: its (meta) parameters must not be trained
        self._call = torch.vmap(functional_loss(base), (0, 0), randomness=randomness)

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.batch_size[:1] != (self.num_members,):
            raise ValueError(f"batch must be stacked over the {self.num_members} members, got batch_size={tuple(batch.batch_size)}")
        try:
            return self._call(self.params, batch)
        except RuntimeError as err:
            if "randomness error mode" in str(err):
                raise RuntimeError(
                    f"{type(self._base[0]).__name__} draws random numbers in forward (e.g. continuous-action candidates, "
                    "or QVIRLLoss(alpha='learn')'s draw of α), which randomness='error' forbids: use "
                    "randomness='different' (independent members) or 'same'"
                ) from err
            if "data-dependent control flow" in str(err):
                raise RuntimeError(
                    f"{type(self._base[0]).__name__} branches on per-member tensor values (Python `if` on a tensor, "
                    "`.nonzero()`, ...), which torch.vmap cannot batch; e.g. a continuous AVRILLoss with "
                    "next_action='demonstrated' scores next-state candidates only on rows without a demonstrated "
                    "next action: use next_action='max' under VmappedLoss"
                ) from err
            raise

    def member(self, index: int) -> nn.Module:
        """A standalone copy of member ``index`` (e.g. to build its actor or save it)."""
        module = copy.deepcopy(self._template[0])
        # in place, so every view of a tensor (a LossModule's TensorDictParams and its registered
        # parameters/buffers, hence state_dict and .to()) holds member `index`'s values
        with torch.no_grad():
            TensorDict.from_module(module).update_(self.params[index].detach())
        return module
