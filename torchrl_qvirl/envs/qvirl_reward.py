"""The learned reward as a TorchRL transform: QVIRL's reward posterior (Lemma 1) on each transition.

An agent can then be trained with any TorchRL algorithm on the learned reward instead of the env's
(reward transfer; ``recipes/reward_transfer.py`` trains DQN this way).
"""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["QVIRLReward", "RewardMode"]

RewardMode = Literal["mean", "lcb", "sample"]
_MODES = ("mean", "lcb", "sample")


class QVIRLReward(Transform):
    r"""Writes the posterior reward of every transition (s, a, s') into ``("next", out_key)``.

    Lemma 1 (Eq. 15) gives R(s, a) ~ N(μ_R, σ_R²) with μ_R = μ_Q(s, a) − γ(1 − d) μ_Q(s', â') from a
    trained :class:`~torchrl_qvirl.objectives.QVIRLLoss` (:meth:`~torchrl_qvirl.objectives.QVIRLLoss.reward_posterior`).
    ``mode``:

    * ``"mean"``: μ_R. In a deterministic env the greedy policy of μ_Q is optimal for this reward at
      the loss's γ (Q_μ is a fixed point of the Bellman optimality equation under R = Q_μ − γ max Q_μ'),
      so train the agent with the same γ.
    * ``"lcb"``: μ_R − κ σ_R (pessimistic about transitions the demonstrations did not pin down).
    * ``"sample"``: μ_R + z σ_R with one z ~ N(0, 1) per episode (per env of a batched env, drawn at
      its reset): a draw whose marginals are the posterior's at every transition, fully correlated
      along the episode (a Thompson-style reward for robust RL). Called outside an env
      (:meth:`forward` on stored transitions) one z is drawn per call.

    ``out_key="reward"`` (default) replaces the env's reward; another key keeps it and adds the
    learned one beside it (registered in the observation spec, like ``RewardSum``). Place it after a
    ``RewardSum`` to keep summing the env's true reward into ``"episode_reward"``.

    The transform also works on stored transitions ``[*B]`` with ``("next", ...)`` entries
    (:meth:`forward`, e.g. as a replay-buffer transform), writing ``("next", out_key)`` ``[*B, 1]``.

    With a :class:`~torchrl_qvirl.modules.RewardPosteriorNetwork` (fitted to the posterior by
    :func:`~torchrl_qvirl.trainers.fit_reward_network`) in place of the loss, the reward is read from
    (s, a) alone, so :meth:`forward` also scores logged (s, a) pairs without next states (writing
    ``out_key`` at the top level then).

    Args:
        loss: the trained posterior (a :class:`QVIRLLoss`, e.g. from :func:`~torchrl_qvirl.load_model`,
            or a fitted :class:`~torchrl_qvirl.modules.RewardPosteriorNetwork`); held as a submodule
            and evaluated without autograd.

    Keyword Args:
        mode: ``"mean"``, ``"lcb"`` or ``"sample"``.
        kappa: κ ≥ 0 of ``"lcb"``.
        out_key: where the reward goes (under ``"next"``).
        seed: seed of the generator of ``"sample"``'s draws (``None``: the global RNG).

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
        >>> from torchrl_qvirl.envs import QVIRLReward
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.99)
        >>> env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), QVIRLReward(loss, mode="lcb", kappa=1.0))
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        loss,
        *,
        mode: RewardMode = "mean",
        kappa: float = 1.0,
        out_key: NestedKey = "reward",
        seed: int | None = None,
    ):
        from torchrl_qvirl.modules.reward_network import RewardPosteriorNetwork
        from torchrl_qvirl.objectives.qvirl import QVIRLLoss

        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if not (isinstance(kappa, (int, float)) and kappa >= 0):
            raise ValueError(f"kappa must be a number >= 0, got {kappa!r}")
        if isinstance(loss, RewardPosteriorNetwork):  # (s, a) only: no next state needed
            state_keys, action_key, next_keys, terminated_key = list(loss.in_keys), loss.action_key, [], None
        elif isinstance(loss, QVIRLLoss):
            if loss.known_dynamics:
                raise ValueError("QVIRLReward scores sampled transitions; a loss with known tabular dynamics has "
                                 "its rewards in loss.tabular_rewards()")
            action_key, terminated_key = loss.tensor_keys.action, loss.tensor_keys.terminated
            state_keys = list(loss.encoder_network.in_keys)
            next_keys = [k for k in state_keys if k != action_key]
        else:
            raise TypeError(f"QVIRLReward needs a trained QVIRLLoss or a RewardPosteriorNetwork, got {type(loss).__name__}")
        if action_key not in state_keys:
            state_keys.append(action_key)
        super().__init__(in_keys=state_keys, out_keys=[out_key])
        self._state_keys, self._next_keys, self._terminated_key = state_keys, next_keys, terminated_key
        self.posterior = loss
        self.mode, self.kappa, self.out_key = mode, float(kappa), out_key
        self._generator = torch.Generator().manual_seed(int(seed)) if seed is not None else None
        self._z: torch.Tensor | None = None  # "sample": the current episode's draw per env

    # ------------------------------------------------------------------ the reward
    def _draw(self, shape) -> torch.Tensor:
        return torch.randn(shape, generator=self._generator)

    @property
    def _needs_next(self) -> bool:
        return self._terminated_key is not None

    def _transitions(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase | None) -> TensorDict:
        next_keys = [*self._next_keys, self._terminated_key] if self._needs_next else []
        missing = [k for k in self._state_keys if k not in tensordict.keys(True)]
        if next_keys:
            have = next_tensordict.keys(True) if next_tensordict is not None else []
            missing += [("next", k) for k in next_keys if k not in have]
        if missing:
            raise KeyError(f"QVIRLReward: the transition lacks {missing}")
        out = TensorDict({k: tensordict.get(k) for k in self._state_keys}, batch_size=tensordict.batch_size)
        if next_keys:
            out["next"] = TensorDict({k: next_tensordict.get(k) for k in next_keys}, batch_size=tensordict.batch_size)
        return out

    def reward(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase | None = None,
               z: torch.Tensor | None = None) -> torch.Tensor:
        """The learned reward of the transitions (``tensordict`` at s with the action, ``next_tensordict``
        at s'; not needed for a :class:`~torchrl_qvirl.modules.RewardPosteriorNetwork`): ``[*B, 1]``."""
        transitions = self._transitions(tensordict, next_tensordict)
        with torch.no_grad():
            if self._needs_next:
                loc, scale = self.posterior.reward_posterior(transitions)
            else:
                loc, scale = self.posterior.moments(transitions)
        if self.mode == "mean":
            r = loc
        elif self.mode == "lcb":
            r = loc - self.kappa * scale
        else:
            z = self._draw(loc.shape) if z is None else z.reshape(loc.shape)
            r = loc + z.to(loc) * scale
        return r.unsqueeze(-1)

    # ------------------------------------------------------------------ env hooks
    def _episode_z(self, batch_shape) -> torch.Tensor:
        if self._z is None or self._z.shape != torch.Size(batch_shape):
            self._z = self._draw(batch_shape)
        return self._z

    def _beside(self) -> bool:
        """True when the learned reward sits beside the env's (an observation entry, not a reward key)."""
        return self.parent is not None and self.out_key not in self.parent.reward_keys

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._beside():  # an observation entry is present at reset too (as RewardSum's): 0 before any step
            shape = (*tensordict_reset.batch_size, 1)
            tensordict_reset.set(self.out_key, torch.zeros(shape, dtype=torch.float32, device=tensordict_reset.device))
        if self.mode == "sample":
            shape = tensordict_reset.batch_size
            mask = None
            if tensordict is not None:
                for key in getattr(self.parent, "reset_keys", ["_reset"]) if self.parent is not None else ["_reset"]:
                    mask = tensordict.get(key, None)
                    if mask is not None:
                        break
            if mask is None or self._z is None or self._z.shape != shape:
                self._z = self._draw(shape)
            else:
                mask = mask.reshape(shape)
                self._z = torch.where(mask, self._draw(shape), self._z)
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        z = self._episode_z(tensordict.batch_size) if self.mode == "sample" else None
        reward = self.reward(tensordict, next_tensordict, z)  # a finished env's z is redrawn at its reset
        next_tensordict.set(self.out_key, reward)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Stored transitions ``[*B]`` with ``("next", ...)``: writes ``("next", out_key)`` ``[*B, 1]``."""
        next_td = tensordict.get("next", None)
        if next_td is None:
            if self._needs_next:
                raise KeyError("QVIRLReward.forward needs transitions with a 'next' entry (or a RewardPosteriorNetwork)")
            tensordict.set(self.out_key, self.reward(tensordict))  # logged (s, a) pairs: beside them
            return tensordict
        next_td.set(self.out_key, self.reward(tensordict, next_td))
        return tensordict

    # ------------------------------------------------------------------ specs
    def _reward_spec(self, like) -> Unbounded:
        return Unbounded(shape=like.shape, dtype=torch.float32, device=like.device)

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        if self.out_key in reward_spec.keys(True, True):
            reward_spec[self.out_key] = self._reward_spec(reward_spec[self.out_key])
        return reward_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        reward_keys = self.parent.reward_keys if self.parent is not None else ["reward"]
        if self.out_key not in reward_keys and self.parent is not None:
            like = self.parent.full_reward_spec[reward_keys[0]]
            observation_spec[self.out_key] = self._reward_spec(like)
        return observation_spec

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, kappa={self.kappa}, out_key={self.out_key!r}"
