"""Fitting a reward network to QVIRL's implied reward posterior (Sec. 3.2's post-hoc variational fit)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from torchrl_qvirl.functional.kl import gaussian_kl

__all__ = ["RewardDistillationLoss"]


class RewardDistillationLoss(LossModule):
    r"""KL from the implied reward posterior to the network's, averaged over transitions::

        loss_reward_fit = mean_i KL( N(μ_R^Q(s_i, a_i), σ_R^Q²) || N(μ_R^θ(s_i, a_i), σ_R^θ²) )

    μ_R^Q, σ_R^Q: Lemma 1 on (s, a, s') from the trained :class:`~torchrl_qvirl.objectives.QVIRLLoss`
    ``posterior`` (read without autograd; not a submodule, so only the network trains); μ_R^θ, σ_R^θ:
    the :class:`~torchrl_qvirl.modules.RewardPosteriorNetwork` at (s, a). This KL direction is
    minimised by matching the moments (the mean where σ_R^Q is small first).

    Input: transitions ``[B]`` (observation, action, ``("next", observation)``, ``("next", "terminated")``).
    Output: ``loss_reward_fit`` and detached ``loc_abs_error``, ``scale_abs_error`` (means over the batch).

    Examples:
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, RewardPosteriorNetwork
        >>> posterior = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)))        # a trained posterior
        >>> loss = RewardDistillationLoss(RewardPosteriorNetwork.mlp(4, 2, num_cells=(16,)), posterior)
        >>> n = 8
        >>> td = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)),
        ...                 next=TensorDict(observation=torch.randn(n, 4),
        ...                                 terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        ...                 batch_size=[n])
        >>> out = loss(td)
        >>> out["loss_reward_fit"].backward()                 # trains the network only
        >>> sorted(out.keys())
        ['loc_abs_error', 'loss_reward_fit', 'scale_abs_error']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``action`` (default ``"action"``)."""

        action: NestedKey = "action"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_reward_fit", "loc_abs_error", "scale_abs_error"]

    def __init__(self, network, posterior, *, action_space: str = "categorical"):
        super().__init__()
        from torchrl_qvirl.objectives.qvirl import QVIRLLoss

        if not isinstance(posterior, QVIRLLoss):
            raise TypeError(f"posterior must be a trained QVIRLLoss, got {type(posterior).__name__}")
        if (network.num_actions is None) != posterior.continuous:
            raise ValueError("the reward network and the posterior must both be discrete- or both continuous-action")
        self.network = network
        self._posterior = [posterior]  # a reference: its parameters are not trained here
        self.action_space = action_space

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        posterior = self._posterior[0]
        obs = [k for k in posterior.encoder_network.in_keys if k != posterior.tensor_keys.action]
        return [*obs, self.tensor_keys.action, *[("next", k) for k in obs], ("next", posterior.tensor_keys.terminated)]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size.numel() == 0:
            raise ValueError("RewardDistillationLoss: the batch of transitions is empty")
        with torch.no_grad():
            target_loc, target_scale = self._posterior[0].reward_posterior(tensordict)
        loc, scale = self.network.moments(tensordict, self.action_space)
        kl = gaussian_kl(target_loc, target_scale, loc, scale)
        return TensorDict({
            "loss_reward_fit": kl.mean(),
            "loc_abs_error": (loc - target_loc).abs().mean().detach(),
            "scale_abs_error": (scale - target_scale).abs().mean().detach(),
        }, batch_size=[])
