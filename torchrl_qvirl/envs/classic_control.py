"""Classic-control environments of the paper's Sec. 4.1 experiment, as TorchRL envs.

:func:`make_classic_env` builds a ``GymEnv`` (gymnasium 0.28.1 backend) with
categorical ``int64`` actions, wrapped in a ``TransformedEnv`` with
``StepCounter`` (``"step_count"``) and ``RewardSum`` (``"episode_reward"``).
With ``num_envs`` it instead wraps an in-process ``gymnasium.vector.SyncVectorEnv``
(batch size ``[num_envs]``, autoreset handled by TorchRL): on a 2-core machine this is
3-5x cheaper per frame than one env per step (measured: CartPole 0.42 ms/step for a single
env vs 0.09 ms/frame with 16 vectorised envs; LunarLander 0.41 vs 0.08 ms).

:data:`CLASSIC_CONTROL_ENVS` holds, per supported env, the observation/action sizes, the
reward prior of the paper (App. C.3: ``N(0, 1)`` for CartPole and Acrobot, ``N(0, 5^2)`` for
LunarLander). The reference returns measured here (trained expert, uniform-random policy) are
:data:`torchrl_qvirl.paper.CLASSIC_CONTROL_RETURNS`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torchrl.envs import EnvBase, GymEnv, GymWrapper, RewardSum, StepCounter, TransformedEnv

__all__ = ["CLASSIC_CONTROL_ENVS", "ClassicControlSpec", "check_classic_env_name", "make_classic_env"]


@dataclass(frozen=True)
class ClassicControlSpec:
    """Static facts about one classic-control env.

    Attributes:
        obs_dim: size of the (flat, float32) observation.
        num_actions: number of discrete actions.
        max_episode_steps: gymnasium ``TimeLimit`` of the env.
        prior_loc / prior_scale: Gaussian reward prior ``N(loc, scale^2)`` (paper App. C.3).

    Examples:
        >>> from torchrl_qvirl.envs import CLASSIC_CONTROL_ENVS, ClassicControlSpec
        >>> spec = CLASSIC_CONTROL_ENVS["CartPole-v1"]
        >>> isinstance(spec, ClassicControlSpec), spec.obs_dim, spec.num_actions, spec.max_episode_steps
        (True, 4, 2, 500)
    """

    obs_dim: int
    num_actions: int
    max_episode_steps: int
    prior_loc: float
    prior_scale: float

    def __getitem__(self, key: str):  # dict-style access, e.g. spec["obs_dim"]
        return getattr(self, key)

    def to_dict(self) -> dict:
        return asdict(self)


#: Supported envs.
CLASSIC_CONTROL_ENVS: dict[str, ClassicControlSpec] = {
    "CartPole-v1": ClassicControlSpec(
        obs_dim=4, num_actions=2, max_episode_steps=500, prior_loc=0.0, prior_scale=1.0,
    ),
    "Acrobot-v1": ClassicControlSpec(
        obs_dim=6, num_actions=3, max_episode_steps=500, prior_loc=0.0, prior_scale=1.0,
    ),
    "LunarLander-v2": ClassicControlSpec(
        obs_dim=8, num_actions=4, max_episode_steps=1000, prior_loc=0.0, prior_scale=5.0,
    ),
}


def check_classic_env_name(name: str) -> ClassicControlSpec:
    """Return the :class:`ClassicControlSpec` of ``name``; raise a clear ``ValueError`` otherwise.

    Examples:
        >>> from torchrl_qvirl.envs import check_classic_env_name
        >>> check_classic_env_name("Acrobot-v1").num_actions
        3
        >>> check_classic_env_name("Pendulum-v1")    # doctest: +ELLIPSIS
        Traceback (most recent call last):
            ...
        ValueError: ...
    """
    try:
        return CLASSIC_CONTROL_ENVS[name]
    except (KeyError, TypeError):
        hint = ""
        if isinstance(name, str):
            close = [k for k in CLASSIC_CONTROL_ENVS if k.split("-")[0].lower() == name.split("-")[0].lower()]
            if close:
                hint = f" (did you mean {close[0]!r}?)"
        raise ValueError(
            f"Unsupported classic-control env {name!r}{hint}. "
            f"Supported: {sorted(CLASSIC_CONTROL_ENVS)} (gymnasium 0.28.1 ids)."
        ) from None


def _fix_terminal_obs_key(env: EnvBase) -> None:
    """Make TorchRL read the true terminal observation of a gymnasium 0.x vector env.

    torchrl 0.15's ``terminal_obs_reader`` looks for ``info["final_obs"]`` (gymnasium >= 1.0
    naming); gymnasium 0.28.1's ``SyncVectorEnv`` writes ``info["final_observation"]``. Without
    this, ``("next", "observation")`` at every ``done`` step of a batched env is all zeros
    (checked with torchrl 0.15.0 / gymnasium 0.28.1), which corrupts bootstrapping at
    truncation and any (s, a, s') demonstration. The key is set on this env's reader instance
    only (no global patch).
    """
    import gymnasium
    from packaging.version import Version
    from torchrl.envs.libs.gym import terminal_obs_reader

    if Version(gymnasium.__version__) >= Version("1.0.0"):
        return
    base = env.base_env if isinstance(env, TransformedEnv) else env
    readers = [r for r in getattr(base, "info_dict_reader", []) if isinstance(r, terminal_obs_reader)]
    if not readers:
        raise RuntimeError("expected a terminal_obs_reader on a GymWrapper of a vector env")
    for reader in readers:
        reader.backend_key = {**type(reader).backend_key, "gymnasium": "final_observation"}


def make_classic_env(
    name: str,
    *,
    seed: int | None = None,
    categorical_action_encoding: bool = True,
    device: str | torch.device = "cpu",
    num_envs: int | None = None,
    reward_transform=None,
) -> EnvBase:
    """Build a classic-control TorchRL env: ``GymEnv`` + ``StepCounter`` + ``RewardSum``.

    Args:
        name: one of :data:`CLASSIC_CONTROL_ENVS` (``"CartPole-v1"``, ``"Acrobot-v1"``,
            ``"LunarLander-v2"``).
        seed: if given, ``env.set_seed(seed)`` is called (vectorised: sub-env ``i`` gets
            ``seed + i``).
        categorical_action_encoding: ``True`` gives a ``Categorical`` ``int64`` action
            spec (an index); ``False`` gives a one-hot action.
        device: device of the env's tensors.
        num_envs: if given, ``num_envs`` copies are stepped in-process by a
            ``gymnasium.vector.SyncVectorEnv`` and the env has batch size ``[num_envs]``
            (finished sub-envs are reset automatically by TorchRL).
        reward_transform: a transform that rewrites the reward (e.g.
            :class:`~torchrl_qvirl.envs.QVIRLReward`); a clone of it is placed before ``RewardSum``, so
            ``"episode_reward"`` sums the rewritten reward.

    Returns:
        a ``TransformedEnv`` whose tensordicts carry ``"observation"``, ``"action"``,
        ``"reward"``, ``"done"``/``"terminated"``/``"truncated"``, ``"step_count"`` and
        ``"episode_reward"``.

    Examples:
        >>> from torchrl_qvirl.envs import make_classic_env
        >>> env = make_classic_env("CartPole-v1", seed=0)
        >>> env.action_spec.n, env.observation_spec["observation"].shape
        (2, torch.Size([4]))
        >>> rollout = env.rollout(3)                 # random actions
        >>> rollout["next", "episode_reward"].squeeze(-1).tolist(), rollout["next", "step_count"].squeeze(-1).tolist()
        ([1.0, 2.0, 3.0], [1, 2, 3])
        >>> make_classic_env("CartPole-v1", num_envs=4).batch_size     # vectorised in-process
        torch.Size([4])
    """
    check_classic_env_name(name)
    if num_envs is None:
        base = GymEnv(name, categorical_action_encoding=categorical_action_encoding, device=device)
    else:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        import gymnasium as gym

        vec = gym.vector.SyncVectorEnv([lambda: gym.make(name) for _ in range(int(num_envs))])
        base = GymWrapper(vec, categorical_action_encoding=categorical_action_encoding, device=device)
        _fix_terminal_obs_key(base)
    # GymWrapper of a vector env is already a TransformedEnv (TorchRL's autoreset transform):
    # append to it rather than nesting TransformedEnvs.
    env = base if isinstance(base, TransformedEnv) else TransformedEnv(base)
    if reward_transform is not None:
        env.append_transform(reward_transform.clone())
    env.append_transform(StepCounter())
    env.append_transform(RewardSum())
    if seed is not None:
        env.set_seed(int(seed))
    return env
