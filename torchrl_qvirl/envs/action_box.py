"""An env transform that narrows a continuous action box: whatever acts on the env (a policy built
on its spec, ``rand_step``, a collector's random warm-up) then acts inside ``[low, high]``.

TorchRL's :class:`~torchrl.envs.transforms.ActionScaling` maps a normalised space affinely onto the
env's box, so its advertised space still spans all of the env's actions. Here the actions are not
rescaled: the advertised box is the narrower one and actions reach the env unchanged (clamped to the
box), which is what a reward learned in that box needs (SafetyCarGoal1's demonstrations span
|a| ≤ 0.04 of [−1, 1]: :func:`~torchrl_qvirl.modules.action_box.demonstration_action_box`).
"""
from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs import Transform

from torchrl_qvirl.modules.action_box import action_box, box_spec

__all__ = ["ActionBox"]


class ActionBox(Transform):
    """Advertise the box ``[low, high]`` (each ``[act]``, inside the env's own) as the action spec and
    clamp the ``action_key`` entry to it on its way to the env (``_inv_call``); shapes as the env's spec.

    Args:
        low, high: ``[act]`` bounds.

    Keyword Args:
        action_key: the action entry (default ``"action"``).

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ActionBox(torch.tensor([-0.5]), torch.tensor([0.5])))
        >>> env.action_spec.space.high
        tensor([0.5000])
        >>> bool(env.rollout(5)["action"].abs().max() <= 0.5)
        True
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, *, action_key: NestedKey = "action"):
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.ndim != 1 or low.shape != high.shape:
            raise ValueError(f"low and high must be [act] vectors of one shape, got {tuple(low.shape)} and {tuple(high.shape)}")
        if not bool(torch.isfinite(low).all() & torch.isfinite(high).all()) or not bool((low < high).all()):
            raise ValueError(f"the box needs finite low < high in every coordinate, got low={low.tolist()}, high={high.tolist()}")
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def transform_action_spec(self, action_spec):
        if isinstance(action_spec, Composite):  # the env's full action spec: narrow its action entry
            key = self.in_keys_inv[0]
            action_spec[key] = self.transform_action_spec(action_spec[key])
            return action_spec
        env_low, env_high = action_box(action_spec)
        if env_low.shape != self.low.shape:
            raise ValueError(f"ActionBox has {self.low.numel()} coordinates, the env's action has {env_low.numel()}")
        if bool((self.low < env_low).any() | (self.high > env_high).any()):
            raise ValueError(f"ActionBox [{self.low.tolist()}, {self.high.tolist()}] is not inside the env's box "
                             f"[{env_low.tolist()}, {env_high.tolist()}]")
        return box_spec(self.low, self.high, action_spec)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        return action.clamp(self.low.to(action.dtype), self.high.to(action.dtype))
