"""Fit a :class:`~torchrl_qvirl.modules.RewardPosteriorNetwork` to a trained posterior's implied rewards."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_qvirl.modules.reward_network import RewardPosteriorNetwork
from torchrl_qvirl.objectives.reward_distillation import RewardDistillationLoss
from torchrl_qvirl.trainers.online import train_steps

__all__ = ["fit_reward_network"]


def fit_reward_network(
    posterior,
    transitions: TensorDictBase,
    network: RewardPosteriorNetwork | None = None,
    *,
    iterations: int = 3000,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
    **network_kwargs,
) -> tuple[RewardPosteriorNetwork, dict]:
    """Train ``network`` (default: :meth:`RewardPosteriorNetwork.mlp` sized from ``transitions``,
    ``network_kwargs`` passed on) by :class:`RewardDistillationLoss` on minibatches of ``transitions``
    ``[N]`` (any (s, a, s') the reward should be known at: demonstrations, online or random
    transitions), through the library's one loop (:func:`~torchrl_qvirl.trainers.online.train_steps`).
    Returns the network and the loop's record.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, RewardPosteriorNetwork
        >>> from torchrl_qvirl.trainers import fit_reward_network
        >>> _ = torch.manual_seed(0)
        >>> posterior = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)))           # a trained posterior
        >>> n = 32
        >>> transitions = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)),
        ...                          next=TensorDict(observation=torch.randn(n, 4),
        ...                                          terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        ...                          batch_size=[n])
        >>> network, record = fit_reward_network(posterior, transitions, iterations=20, batch_size=16, num_cells=(16,))
        >>> isinstance(network, RewardPosteriorNetwork)
        True
        >>> network(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))["reward_scale"].shape   # (s, a) alone
        torch.Size([3, 2])
    """
    if transitions.batch_dims != 1 or transitions.batch_size[0] == 0:
        raise ValueError(f"transitions must be a non-empty [N] TensorDict, got batch_size={tuple(transitions.batch_size)}")
    torch.manual_seed(seed)
    if network is None:
        obs_dim = transitions["observation"].shape[-1]
        if posterior.continuous:
            network = RewardPosteriorNetwork.mlp(obs_dim, None, action_dim=transitions["action"].shape[-1], **network_kwargs)
        else:
            network = RewardPosteriorNetwork.mlp(obs_dim, posterior.encoder_network.num_actions, **network_kwargs)
    loss = RewardDistillationLoss(network, posterior)
    generator = torch.Generator().manual_seed(seed)
    n = transitions.batch_size[0]

    def sample():
        return transitions[torch.randint(n, (min(batch_size, n),), generator=generator)]

    stats = train_steps(loss, sample, iterations, lr=lr, progress=progress, log_every=max(1, iterations // 10))
    return network, stats
