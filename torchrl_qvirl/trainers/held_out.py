"""Training length chosen on held-out demonstrations: every ``every`` steps, each member's greedy apprentice is
scored on demonstrations it was not trained on, and the member's parameters at its best score are kept.

A :class:`~torchrl_qvirl.trainers.TrainingLoop` ``evaluate`` hook and a ``stateful`` entry at once, so the
scores and the best parameters are checkpointed and resumed with the run. TorchRL's trainers select on an
env's return (``Trainer`` hooks with a recorder); this selects on demonstrations only, never on test episodes.
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

__all__ = ["HeldOutSelection"]


class HeldOutSelection:
    """Per member k: the greedy action accuracy on ``held_out[k]`` (the share of its rows where the apprentice
    takes the demonstrated action) at every evaluation, and the parameters at the first best score.

    Args:
        module: the trained module: one loss (K = 1) or a :class:`~torchrl_qvirl.trainers.ensemble.VmappedLoss`
            of K (its ``params`` stacked ``[K, ...]``).
        held_out: K demonstration sets ``[N_k]`` (``observation``, ``action`` as an index), one a member.
        actor: ``actor(loss) -> TensorDictModule`` writing ``action`` (an index) from ``observation``, e.g.
            ``partial(apprentice_actor, "bc")``.

    Examples:
        >>> import torch
        >>> from functools import partial
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.trainers import HeldOutSelection
        >>> from torchrl_qvirl.trainers.offline import OfflineConfig, apprentice_actor, make_offline_loss
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> loss = make_offline_loss("bc", 4, 2, OfflineConfig(num_cells=(8,)), num_expert=10)
        >>> demos = TensorDict(observation=torch.randn(10, 4), action=torch.randint(0, 2, (10,)), batch_size=[10])
        >>> select = HeldOutSelection(loss, [demos], partial(apprentice_actor, "bc"))
        >>> row = select(100)                      # the loop calls it every `evaluate_every` steps
        >>> sorted(row), select.best_step
        (['held_out_accuracy'], [100])
        >>> len(select.best_members())
        1
    """

    def __init__(self, module: nn.Module, held_out: Sequence[TensorDictBase], actor: Callable[[nn.Module], nn.Module]):
        if len(held_out) == 0 or any(d.batch_size.numel() == 0 for d in held_out):
            raise ValueError("HeldOutSelection needs one non-empty held-out demonstration set per member")
        self.module, self.held_out, self.actor = module, list(held_out), actor
        self.vmapped = hasattr(module, "member")
        members = module.params.batch_size[0] if self.vmapped else 1
        if members != len(self.held_out):
            raise ValueError(f"{members} member(s) but {len(self.held_out)} held-out set(s): one set a member")
        self.best_accuracy = [float("-inf")] * members
        self.best_step = [0] * members
        self.best_params = self._params().apply(lambda t: t.detach().clone().requires_grad_(False))  # plain tensors

    def _params(self) -> TensorDictBase:
        return self.module.params if self.vmapped else TensorDict.from_module(self.module)

    def _member(self, k: int) -> nn.Module:
        return self.module.member(k) if self.vmapped else self.module

    @torch.no_grad()
    def __call__(self, step: int) -> dict:
        """Score every member at ``step``; keep the parameters of each member that improved. Returns
        ``{"held_out_accuracy": [K accuracies]}`` (the loop's evaluation row)."""
        scores, params = [], self._params()
        for k, demos in enumerate(self.held_out):
            actor = self.actor(self._member(k))
            taken = actor(demos.select("observation").clone()).get("action").reshape(-1)
            accuracy = float((taken == demos.get("action").reshape(-1)).float().mean())
            scores.append(round(accuracy, 6))
            if accuracy > self.best_accuracy[k]:
                self.best_accuracy[k], self.best_step[k] = accuracy, int(step)
                if self.vmapped:
                    self.best_params[k].update_(params[k].detach())
                else:
                    self.best_params.update_(params.detach())
        return {"held_out_accuracy": scores}

    @torch.no_grad()
    def best_members(self) -> list[nn.Module]:
        """The K members at their best held-out score (copies; the trained module is left as it is)."""
        if self.vmapped:
            current = self.module.params.detach().clone()
            self.module.params.update_(self.best_params)
            members = [self.module.member(k) for k in range(len(self.held_out))]
            self.module.params.update_(current)
            return members
        best = copy.deepcopy(self.module)
        TensorDict.from_module(best).update_(self.best_params)
        return [best]

    def state_dict(self) -> dict:
        return {"best_accuracy": list(self.best_accuracy), "best_step": list(self.best_step),
                "best_params": self.best_params.to_dict()}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        self.best_accuracy, self.best_step = list(state["best_accuracy"]), list(state["best_step"])
        self.best_params.update_(TensorDict(state["best_params"], batch_size=self.best_params.batch_size))
