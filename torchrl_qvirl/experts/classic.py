"""Expert policies for the classic-control experiment (paper Sec. 4.1): build, save, load, evaluate.

The experts are greedy DQN policies: a ``QValueActor`` (argmax over the Q-values of a 2x256
ReLU MLP on ``"observation"``), trained by ``recipes/train_expert.py`` (double DQN, Huber
loss, Adam, ``SoftUpdate`` target, ``TensorDictReplayBuffer(LazyTensorStorage)``,
epsilon-greedy annealing, 16 in-process vectorised envs). The paper used PPO experts; for
IRL only the demonstrations' quality matters, and the choice here is by measured wall time to
expert level on this machine (2 cores shared with other jobs, load average 3-5, torch 1 thread;
greedy evaluations on 20 episodes; one seed each):

==============  =====================================  =======================================
env             DQN (this recipe)                      PPO probe (``results/experts/ppo_probe.py``)
==============  =====================================  =======================================
CartPole-v1     500 at 73 s / 30k frames               500 at 13 s / 20k frames
Acrobot-v1      -75 at 230 s / 60k frames              not run
LunarLander-v2  209 at 606 s / 200k, 284 at 955 s /    best 98 (at 217 s), -12 at the 331 s cap /
                270k frames (100 ep.: 271 +- 37)       614k frames: not at 200 within 5.5 min
==============  =====================================  =======================================

PPO wins on CartPole (either choice costs about a minute there). LunarLander decides the
budget: the PPO probe was at -12 (best 98) after its 5.5-minute cap, while DQN reached 209 at
10 minutes and 271 +- 37 (100 fresh episodes) at 16. PPO collects ~6.6x more frames per
second here (1850 vs 280: DQN's per-frame cost is its gradient updates), so a tuned PPO run
of ~1M frames might land at a similar wall time; that was not measured, whereas DQN is
measured to reach every target within the budget with one recipe, so DQN it is.

Checkpoints (``experts/<env>.pt``) hold the actor's ``state_dict`` plus a small metadata
dict (env name, architecture, training frames, measured mean return); a 2x256 MLP is about
270-280 KB in float32.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, QValueActor

from torchrl_qvirl.record.atomic import atomic_torch_save
from torchrl_qvirl.record.evaluate import episode_summary, first_episodes
from torchrl_qvirl.envs.classic_control import check_classic_env_name, make_classic_env

__all__ = ["UniformRandomPolicy", "evaluate_policy", "load_expert", "make_expert_policy", "save_expert"]

CHECKPOINT_FORMAT = "torchrl_qvirl.expert/1"
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def make_expert_policy(
    env_name: str,
    *,
    num_cells: Sequence[int] = (256, 256),
    activation: str = "relu",
    device: str | torch.device = "cpu",
) -> QValueActor:
    """A ``QValueActor`` over an MLP ``observation -> Q[num_actions]`` for ``env_name``.

    It reads ``"observation"`` and writes ``"action_value"``, ``"chosen_action_value"`` and a
    categorical ``int64`` ``"action"`` (the argmax), matching :func:`make_classic_env`.
    Unbatched and batched inputs (``[*B, obs_dim]``) both work.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.experts import make_expert_policy
        >>> policy = make_expert_policy("CartPole-v1", num_cells=(32,))
        >>> td = policy(TensorDict(observation=torch.zeros(5, 4), batch_size=[5]))
        >>> td["action_value"].shape, td["action"].shape, td["action"].dtype
        (torch.Size([5, 2]), torch.Size([5]), torch.int64)
    """
    info = check_classic_env_name(env_name)
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
    net = MLP(
        in_features=info.obs_dim,
        out_features=info.num_actions,
        num_cells=list(num_cells),
        activation_class=_ACTIVATIONS[activation],
        device=device,
    )
    spec = Categorical(info.num_actions, shape=(), dtype=torch.int64, device=device)
    return QValueActor(net, in_keys=["observation"], spec=spec, action_space="categorical")


class UniformRandomPolicy:
    """Uniform random categorical actions (the ``random_return`` baseline), seeded.

    Writes an ``int64`` ``"action"`` of the tensordict's batch shape and ignores the
    exploration type.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.experts import UniformRandomPolicy
        >>> policy = UniformRandomPolicy("Acrobot-v1", seed=0)
        >>> actions = policy(TensorDict(batch_size=[1000]))["action"]
        >>> actions.dtype, sorted(actions.unique().tolist())
        (torch.int64, [0, 1, 2])
    """

    def __init__(self, env_name: str, seed: int = 0):
        self.num_actions = check_classic_env_name(env_name).num_actions
        self.generator = torch.Generator().manual_seed(int(seed))

    def __call__(self, tensordict):
        tensordict.set("action", torch.randint(self.num_actions, tensordict.batch_size, generator=self.generator))
        return tensordict


def save_expert(policy: nn.Module, path: str | Path, metadata: dict[str, Any]) -> Path:
    """Save ``policy.state_dict()`` and ``metadata`` to ``path`` (a ``.pt`` file).

    ``metadata`` must hold plain Python values (it is loaded with ``weights_only=True``) and
    must name ``env_name``; ``num_cells`` / ``activation`` default to the
    :func:`make_expert_policy` defaults when absent. Returns the path written.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.experts import make_expert_policy, save_expert
        >>> policy = make_expert_policy("CartPole-v1", num_cells=(32,))
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_expert(policy, Path(folder) / "cartpole.pt", {"env_name": "CartPole-v1", "num_cells": [32]})
        ...     path.name, path.stat().st_size > 0
        ('cartpole.pt', True)
    """
    if "env_name" not in metadata:
        raise ValueError("metadata must contain 'env_name'")
    check_classic_env_name(metadata["env_name"])
    meta = {"num_cells": [256, 256], "activation": "relu", **metadata}
    meta["num_cells"] = [int(c) for c in meta["num_cells"]]
    state = {k: v.detach().cpu().clone().contiguous() for k, v in policy.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "metadata": meta, "state_dict": state}, path)
    return path


def load_expert(path: str | Path, *, device: str | torch.device = "cpu", return_metadata: bool = False):
    """Rebuild the expert saved by :func:`save_expert`.

    Returns the policy (a ``QValueActor`` in eval mode), or ``(policy, metadata)`` with
    ``return_metadata=True``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.experts import load_expert, make_expert_policy, save_expert
        >>> policy = make_expert_policy("CartPole-v1", num_cells=(32,))
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_expert(policy, Path(folder) / "cartpole.pt", {"env_name": "CartPole-v1", "num_cells": [32]})
        ...     loaded, metadata = load_expert(path, return_metadata=True)
        >>> metadata["env_name"], loaded.training
        ('CartPole-v1', False)
        >>> obs = TensorDict(observation=torch.randn(3, 4), batch_size=[3])
        >>> torch.equal(loaded(obs.clone())["action_value"], policy(obs.clone())["action_value"])
        True
    """
    ckpt = torch.load(Path(path), map_location=device, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a torchrl_qvirl expert checkpoint ({CHECKPOINT_FORMAT})")
    meta = ckpt["metadata"]
    policy = make_expert_policy(
        meta["env_name"], num_cells=meta["num_cells"], activation=meta["activation"], device=device
    )
    policy.load_state_dict(ckpt["state_dict"])
    policy.eval()
    return (policy, meta) if return_metadata else policy


@torch.no_grad()
def evaluate_policy(
    env_name: str,
    policy,
    num_episodes: int = 100,
    seed: int = 0,
    *,
    num_envs: int | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    reward_transform=None,
    gamma: float | None = None,
) -> dict[str, Any]:
    """Run ``num_episodes`` full episodes of ``policy`` and report their returns.

    Episodes run in chunks of ``num_envs`` (default ``min(num_episodes, 50)``) in-process
    vectorised envs; chunk ``k`` is seeded with ``seed + k * num_envs`` (sub-env ``i`` with
    ``+ i``), so results are reproducible for a given ``seed``. Only the first episode of each
    sub-env counts. The policy acts under ``exploration_type`` (greedy by default). With
    ``reward_transform`` (e.g. :class:`~torchrl_qvirl.envs.QVIRLReward`) the returns are of the
    rewritten reward. ``gamma``: report discounted returns Σ_t γ^t r_t instead of the sums.

    Returns:
        the dict of :func:`~torchrl_qvirl.record.evaluate_episodes` (one schema): the returns as
        ``"episode_reward"`` (list of float) with ``"mean_reward"``, ``"sem_reward"`` and ``"std_reward"``
        (the population std), ``"episode_lengths"`` (list of int), ``"num_episodes"``, ``"seed"`` and
        ``"wall_s"``.

    Examples:
        >>> from torchrl_qvirl.experts import UniformRandomPolicy, evaluate_policy
        >>> out = evaluate_policy("CartPole-v1", UniformRandomPolicy("CartPole-v1", seed=0), num_episodes=4, seed=0)
        >>> out["num_episodes"], out["episode_reward"] == [float(n) for n in out["episode_lengths"]]   # CartPole: +1 a step
        (4, True)
        >>> again = evaluate_policy("CartPole-v1", UniformRandomPolicy("CartPole-v1", seed=0), num_episodes=4, seed=0)
        >>> again["episode_reward"] == out["episode_reward"]
        True
    """
    info = check_classic_env_name(env_name)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    chunk = int(num_envs or min(num_episodes, 50))
    returns: list[float] = []
    lengths: list[int] = []
    wall_start = time.perf_counter()
    start = 0
    while start < num_episodes:
        n = min(chunk, num_episodes - start)
        env = make_classic_env(env_name, seed=seed + start, num_envs=n, reward_transform=reward_transform)
        # TimeLimit ends every episode within max_episode_steps (+1 step for the reset)
        discounted = gamma is not None
        totals, lens = first_episodes(env, policy, n, info.max_episode_steps + 1, sum_keys=("reward",) if discounted else (),
                                      episode_keys={} if discounted else {"reward": "episode_reward"}, gamma=gamma,
                                      exploration_type=exploration_type, must_finish=True)
        env.close()
        returns += totals["reward"]
        lengths += lens
        start += n
    return episode_summary(len(returns), int(seed), {"reward": returns}, lengths, time.perf_counter() - wall_start)


