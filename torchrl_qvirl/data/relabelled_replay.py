"""One offline dataset under K reward labellings, sampled for K members in one call (a vmapped
offline-RL update, :func:`~torchrl_qvirl.trainers.iql.train_iql`)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["RelabelledReplay", "TRANSITION_KEYS"]

#: The entries an offline-RL loss reads from a dataset row (the reward comes from the labelling).
TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "done"), ("next", "terminated"))


class RelabelledReplay:
    """K members on one ``[N]`` dataset, member k with its own reward column ``rewards[k]``.

    :meth:`sample` returns a ``[K, B]`` TensorDict (``[B]`` when ``squeeze`` and K = 1) of transitions
    with ``("next", "reward") [K, B, 1]`` from each member's column: member k draws B rows uniformly
    with replacement from its own generator (seed ``1000 · seeds[k] + 17``), so two members given the
    same seed see the same rows (common random numbers: their runs differ only in the reward), and a
    member's rows do not depend on which members train beside it.

    Why not K TorchRL :class:`~torchrl.data.ReplayBuffer`\\ s: the dataset (hundreds of thousands of
    rows) would be stored K times, and K ``sample()`` calls plus a stack cost more than the gather of
    one ``[K, B]`` index used here (see :class:`~torchrl_qvirl.data.MemberReplay`).

    Args:
        dataset: ``[N]`` transitions with :data:`TRANSITION_KEYS`.
        rewards: ``[K, N]`` (or ``[N]`` for one member) float reward labels, finite.

    Keyword Args:
        batch_size: B.
        seeds: K member seeds (default ``0 .. K-1``).
        squeeze: K = 1 samples ``[B]`` (for a plain, un-vmapped loss).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import RelabelledReplay
        >>> labels = torch.stack([torch.zeros(22), torch.ones(22)])            # K = 2 reward columns
        >>> replay = RelabelledReplay(demos, labels, batch_size=5, seeds=[0, 0])
        >>> batch = replay.sample()
        >>> batch.batch_size, batch["next", "reward"][:, :, 0].tolist()
        (torch.Size([2, 5]), [[0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0]])
        >>> torch.equal(batch[0]["observation"], batch[1]["observation"])      # the same seed: the same rows
        True
    """

    def __init__(self, dataset: TensorDictBase, rewards: torch.Tensor, *, batch_size: int = 256,
                 seeds: Sequence[int] | None = None, squeeze: bool = True):
        if dataset.batch_dims != 1 or dataset.batch_size[0] == 0:
            raise ValueError(f"dataset must be a non-empty [N] TensorDict, got batch_size={tuple(dataset.batch_size)}")
        n = dataset.batch_size[0]
        missing = [k for k in TRANSITION_KEYS if k not in dataset.keys(True)]
        if missing:
            raise KeyError(f"dataset lacks {missing}")
        rewards = torch.as_tensor(rewards)
        if rewards.ndim == 1:
            rewards = rewards.unsqueeze(0)
        if rewards.ndim != 2 or rewards.shape[1] != n:
            raise ValueError(f"rewards must be [K, {n}] (one label per dataset row), got {tuple(rewards.shape)}")
        if not rewards.is_floating_point() or not torch.isfinite(rewards).all():
            raise ValueError("rewards must be finite floats (a labelling gave NaN or inf)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        k = rewards.shape[0]
        seeds = list(range(k)) if seeds is None else [int(s) for s in seeds]
        if len(seeds) != k:
            raise ValueError(f"{len(seeds)} seeds for {k} reward columns")
        self.storage = dataset.select(*TRANSITION_KEYS).clone()
        self.rewards = rewards.to(torch.float32).clone()
        self.batch_size, self.seeds, self.squeeze = int(batch_size), seeds, bool(squeeze)
        self.generators = [torch.Generator().manual_seed(1000 * s + 17) for s in seeds]
        self._members = torch.arange(k).unsqueeze(-1)

    @property
    def num_members(self) -> int:
        return self.rewards.shape[0]

    def sample(self) -> TensorDict:
        n, b = self.rewards.shape[1], self.batch_size
        index = torch.stack([torch.randint(n, (b,), generator=g) for g in self.generators])  # [K, B]
        rows = self.storage[index]  # [K, B]
        rows.set(("next", "reward"), self.rewards[self._members, index].unsqueeze(-1))
        return rows[0] if self.squeeze and self.num_members == 1 else rows

    def state_dict(self) -> dict:
        """The members' sampling RNG states (the data is rebuilt from the dataset and the labels)."""
        return {"generators": [g.get_state() for g in self.generators], "shape": list(self.rewards.shape),
                "seeds": list(self.seeds)}

    def load_state_dict(self, state: dict) -> None:
        if list(state["shape"]) != list(self.rewards.shape) or list(state["seeds"]) != list(self.seeds):
            raise ValueError(f"checkpoint replay of shape {state['shape']} and seeds {state['seeds']} != this one's "
                             f"{list(self.rewards.shape)}, {self.seeds}")
        for g, g_state in zip(self.generators, state["generators"]):
            g.set_state(g_state)
