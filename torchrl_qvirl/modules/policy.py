"""The continuous-action apprentice as a TorchRL policy network (a probabilistic actor).

Instead of scoring N uniform candidates at every step (App. B.3), a tanh-Gaussian policy is trained
alongside the posterior to maximise E_{a~π}[μ_Q(s, a) − κ σ_Q(s, a)] + entropy (Eq. 11 as an actor
objective, :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss`). It is TorchRL's usual SAC actor:
``MLP → NormalParamExtractor → TanhNormal`` in a :class:`~torchrl.modules.ProbabilisticActor`, so

* ``ExplorationType.DETERMINISTIC`` (evaluation) gives the tanh of the Gaussian mean: deterministic
  and one MLP call, no candidate scoring;
* ``ExplorationType.RANDOM`` (the collector's default) samples a ~ π(·|s): the apprentice's own
  exploration.
"""
from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from torchrl_qvirl.modules.action_box import action_box
from torchrl_qvirl.modules.encoder import _ACTIVATIONS
from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = ["make_posterior_policy", "POLICY_SCALE_MIN"]

#: Lower bound of the policy's Gaussian scale (before the tanh): keeps log π finite.
POLICY_SCALE_MIN = 1e-3


def make_posterior_policy(
    obs_dim: int,
    action_spec,
    *,
    num_cells: Sequence[int] = (128, 128),
    activation: str = "relu",
    standardizer: InputStandardizer | None = None,
    observation_key="observation",
    action_key="action",
) -> ProbabilisticActor:
    """A TanhNormal :class:`~torchrl.modules.ProbabilisticActor` over the box of ``action_spec``.

    ``observation [*B, obs_dim]`` → ``loc``, ``scale`` ``[*B, act]`` → ``action [*B, act]`` in
    [low, high] (plus ``action_log_prob [*B]`` when sampled with ``return_log_prob``). Deterministic by
    default (``default_interaction_type=DETERMINISTIC``), random under
    ``set_exploration_type(ExplorationType.RANDOM)`` and in collectors.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
        >>> policy = make_posterior_policy(5, spec, num_cells=(16,))
        >>> policy(TensorDict(observation=torch.randn(3, 5), batch_size=[3]))["action"].shape
        torch.Size([3, 2])
    """
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
    low, high = action_box(action_spec)
    if standardizer is not None and standardizer.loc.shape[0] != obs_dim:
        raise ValueError(f"standardizer has {standardizer.loc.shape[0]} features, obs_dim is {obs_dim}")
    body = MLP(in_features=obs_dim, out_features=2 * low.numel(), num_cells=list(num_cells),
               activation_class=_ACTIVATIONS[activation])
    layers = ([standardizer] if standardizer is not None else []) + [
        body, NormalParamExtractor(scale_lb=POLICY_SCALE_MIN)]
    module = TensorDictModule(nn.Sequential(*layers), in_keys=[observation_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        default_interaction_type=ExplorationType.DETERMINISTIC,
        return_log_prob=False,
    )
