"""Behavioural cloning, the imitation baseline: TorchRL's :class:`~torchrl.objectives.BCLoss` as it is, its
parameters declared."""
from __future__ import annotations

from tensordict.nn import TensorDictParams
from torchrl.objectives import BCLoss as _TorchRLBCLoss


class BCLoss(_TorchRLBCLoss):
    """TorchRL's :class:`~torchrl.objectives.BCLoss`, unchanged, with ``target_actor_network_params`` declared.

    TorchRL 0.15's ``BCLoss`` turns its actor functional through ``convert_to_functional``, which checks that
    ``actor_network``, ``actor_network_params`` and ``target_actor_network_params`` are annotated on the class and
    warns (a ``UserWarning`` at every construction) because the last one is not. BC has no target network, so the
    annotation is all that differs: the loss, its keys and its ``state_dict`` are TorchRL's.

    Examples:
        >>> import torch, warnings
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_qvirl.objectives import BCLoss
        >>> actor = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("error")
        ...     loss = BCLoss(actor, loss_function="l2")
        >>> td = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 2), batch_size=[4])
        >>> sorted(loss(td).keys())
        ['loss_bc']
    """

    target_actor_network_params: TensorDictParams
