"""Reward labels of an offline dataset: a reward model's rewrite of its ``("next", "reward")`` column,
trajectory returns under a labelling, the usual return-range scale, SEABO's demonstration choice (the
dataset's best trajectory), and the labels saved beside the dataset with their provenance."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_qvirl.record.atomic import atomic_torch_save, atomic_write_json

__all__ = ["label_rewards", "trajectory_returns", "return_range_scale", "top_return_trajectories",
           "save_reward_labels", "load_reward_labels", "RETURN_RANGE"]

#: The usual rule for offline RL on locomotion data: rewards scaled so that trajectory returns span this.
RETURN_RANGE = 1000.0


def label_rewards(dataset: TensorDictBase, reward: Callable[[TensorDictBase], TensorDictBase], *,
                  chunk_size: int = 16384, seed: int = 0, key="reward") -> torch.Tensor:
    """The labels ``[N]`` (float32) that ``reward`` (a transform such as
    :class:`~torchrl_qvirl.envs.QVIRLReward` or :class:`~torchrl_qvirl.envs.SEABOReward`, called on
    stored transitions and writing ``("next", key)``) gives the ``[N]`` dataset, ``chunk_size`` rows at a
    time, without autograd. Seeded: the torch RNG is forked and seeded with ``seed`` (a model that
    draws, as QVIRL's next-state candidates do, then labels the same way whatever ran before), and the
    caller's RNG is left untouched. Raises if a label is not finite.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import label_rewards
        >>> def entered_goal(td):                                # any transform writing ("next", "reward")
        ...     return td.set(("next", "reward"), td["next", "observation"][:, 2:3])
        >>> labels = label_rewards(demos, entered_goal, chunk_size=8)
        >>> labels.shape, labels.sum().item()                   # the 5 runs enter the goal once each
        (torch.Size([22]), 5.0)
    """
    if dataset.batch_dims != 1 or dataset.batch_size[0] == 0:
        raise ValueError(f"dataset must be a non-empty [N] TensorDict, got batch_size={tuple(dataset.batch_size)}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    n = dataset.batch_size[0]
    out = torch.empty(n, dtype=torch.float32)
    keep = [k for k in dataset.keys(True, True) if not (isinstance(k, tuple) and k[0] == "next" and k[-1] == key)]
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(int(seed))
        for start in range(0, n, chunk_size):
            chunk = dataset[start:start + chunk_size].select(*keep).clone()
            labelled = reward(chunk)
            out[start:start + chunk.batch_size[0]] = labelled.get(("next", key)).reshape(-1).to(torch.float32)
    bad = (~torch.isfinite(out)).nonzero()
    if bad.numel():
        raise ValueError(f"the reward gave {bad.numel()} non-finite labels (first at row {int(bad[0])})")
    return out


def trajectory_returns(dataset: TensorDictBase, rewards: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ids, returns)``: each trajectory's (``traj_id``) undiscounted sum of ``rewards [N]``, ids sorted.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import trajectory_returns
        >>> ids, returns = trajectory_returns(demos, torch.ones(22))     # the trajectories' lengths
        >>> ids.tolist(), returns.tolist()
        ([0, 1, 2, 3, 4], [4.0, 4.0, 6.0, 4.0, 4.0])
    """
    ids = dataset.get("traj_id").reshape(-1)
    rewards = torch.as_tensor(rewards).reshape(-1).double()
    if rewards.numel() != ids.numel():
        raise ValueError(f"{rewards.numel()} rewards for {ids.numel()} dataset rows")
    uniq, inverse = torch.unique(ids, return_inverse=True)
    return uniq, torch.zeros(uniq.numel(), dtype=torch.float64).index_add_(0, inverse, rewards)


def return_range_scale(dataset: TensorDictBase, rewards: torch.Tensor) -> float:
    """``RETURN_RANGE / (max − min trajectory return)`` under ``rewards`` (IQL's rule on locomotion data);
    raises when every trajectory has the same return (nothing to scale by).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import return_range_scale
        >>> return_range_scale(demos, torch.ones(22))          # 1000 / (6 - 4)
        500.0
    """
    _, returns = trajectory_returns(dataset, rewards)
    spread = float(returns.max() - returns.min())
    if not spread > 0:
        raise ValueError("every trajectory has the same return under this labelling: no return range to scale by")
    return RETURN_RANGE / spread


def top_return_trajectories(dataset: TensorDictBase, num_trajectories: int = 1, *,
                            rewards: torch.Tensor | None = None) -> TensorDictBase:
    """The ``num_trajectories`` trajectories of highest return (``rewards``, default the dataset's own
    ``("next", "reward")``), rows in dataset order: SEABO's demonstration (its top-1 trajectory).
    Only trajectories that end in the dataset (a ``done`` last row) compete.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import top_return_trajectories
        >>> best = top_return_trajectories(demos, 1, rewards=torch.ones(22))     # the longest run
        >>> best["traj_id"].unique().tolist(), best.batch_size[0]
        ([2], 6)
    """
    rewards = dataset.get(("next", "reward")).reshape(-1) if rewards is None else rewards
    ids, returns = trajectory_returns(dataset, rewards)
    done = dataset.get(("next", "done")).reshape(-1)
    traj = dataset.get("traj_id").reshape(-1)
    ended = torch.isin(ids, traj[done])
    if int(ended.sum()) < num_trajectories:
        raise ValueError(f"the dataset holds {int(ended.sum())} complete trajectories, {num_trajectories} asked for")
    ranked = ids[ended][torch.argsort(returns[ended], descending=True, stable=True)]
    return dataset[torch.isin(traj, ranked[:num_trajectories])]


def _labels_path(directory: Path, name: str) -> Path:
    return Path(directory) / f"{name}.pt"


def save_reward_labels(directory: str | Path, name: str, rewards: torch.Tensor, provenance: dict) -> Path:
    """``directory/<name>.pt`` (the ``[N]`` labels) and ``directory/<name>.json`` (``provenance``: the reward
    model, its settings, the dataset, the seed; plus N and the labels' summary), both written atomically.
    ``directory`` holds labels only (it is not the dataset's pool folder, whose saving replaces it whole).

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from torchrl_qvirl.data import load_reward_labels, save_reward_labels
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_reward_labels(folder, "qvirl_mean", torch.tensor([0.5, 1.0, 1.5]), {"model": "qvirl", "seed": 0})
        ...     path.name, load_reward_labels(folder, "qvirl_mean", num_transitions=3, provenance={"seed": 0}).tolist()
        ('qvirl_mean.pt', [0.5, 1.0, 1.5])
    """
    rewards = torch.as_tensor(rewards, dtype=torch.float32).reshape(-1).clone()
    meta = {**provenance, "num_transitions": rewards.numel(),
            "summary": {"mean": float(rewards.mean()), "std": float(rewards.std()) if rewards.numel() > 1 else 0.0,
                        "min": float(rewards.min()), "max": float(rewards.max())}}
    path = atomic_torch_save({"rewards": rewards, "provenance": meta}, _labels_path(Path(directory), name))
    atomic_write_json(Path(directory) / f"{name}.json", meta)
    return path


def load_reward_labels(directory: str | Path, name: str, *, num_transitions: int | None = None,
                       provenance: dict | None = None) -> torch.Tensor | None:
    """The labels saved by :func:`save_reward_labels`, or None when there are none. ``num_transitions``
    and the entries of ``provenance`` must match what was saved (labels of another dataset or model are
    refused, naming the file and the entries that differ).

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from torchrl_qvirl.data import load_reward_labels, save_reward_labels
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     missing = load_reward_labels(folder, "seabo")                    # none saved yet
        ...     _ = save_reward_labels(folder, "seabo", torch.zeros(4), {"beta": 0.5})
        ...     labels = load_reward_labels(folder, "seabo", num_transitions=4, provenance={"beta": 0.5})
        ...     try:
        ...         load_reward_labels(folder, "seabo", provenance={"beta": 1.0})   # made with other settings
        ...     except ValueError:
        ...         refused = True
        >>> missing, labels.shape, refused
        (None, torch.Size([4]), True)
    """
    path = _labels_path(Path(directory), name)
    if not path.exists():
        return None
    try:
        state = torch.load(path, weights_only=True)
        rewards, meta = state["rewards"], state["provenance"]
    except Exception as err:  # noqa: BLE001 -- any unreadable file: say which
        raise RuntimeError(f"{path}: unreadable reward labels ({type(err).__name__}: {err})") from err
    if num_transitions is not None and rewards.numel() != num_transitions:
        raise ValueError(f"{path}: {rewards.numel()} labels for a dataset of {num_transitions} transitions")
    differ = {k: (meta.get(k), v) for k, v in (provenance or {}).items()
              if json.dumps(meta.get(k), sort_keys=True) != json.dumps(v, sort_keys=True)}
    if differ:
        raise ValueError(f"{path} was made with other settings (saved, asked): {differ}; delete it to relabel")
    if not torch.isfinite(rewards).all():
        raise ValueError(f"{path}: non-finite labels")
    return rewards

