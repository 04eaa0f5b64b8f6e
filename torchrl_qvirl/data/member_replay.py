"""The strictly-batch replay of K ensemble members (K seeds, each its own demonstrations), sampled
in one call for a vmapped update (:class:`~torchrl_qvirl.trainers.VmappedLoss`)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase, pad

__all__ = ["MemberReplay"]

#: Bookkeeping entries of recorded demonstrations that no loss reads: not stored.
_DROPPED_KEYS = ("index", "_weight")


class MemberReplay:
    """K members' expert transitions, sampled for all members at once.

    :meth:`sample` returns a ``[K]`` TensorDict with ``expert [K, B]`` and ``kl [K, B]``: for each
    member k, B rows drawn uniformly with replacement from its own ``N_k`` transitions, and B more
    for the KL with ``kl_weight = N_k / B`` and ``source = 0`` (expert): the strictly-batch batch of
    :class:`~torchrl_qvirl.data.QVIRLReplay` (App. B.1), the same distribution, and member k's
    rows come only from member k's data. Member k draws from its own generator (seed
    ``1000 · seed + k``), so its rows do not depend on how many members train beside it, and they are
    the rows a :class:`QVIRLReplay` seeded the same way samples (index for index).

    Why not K :class:`QVIRLReplay`\\ s and ``torch.stack``: each TorchRL ``sample()`` indexes its
    storage leaf by leaf, and at K = 10 the ten samples and the stack cost 3.7 ms a step on this CPU,
    more than the vmapped classic-control update itself (5.8 ms). Here one ``[K, 2B]`` index
    and one gather per leaf serve all members: the members' sets are padded to the largest ``N_k``
    and stacked; padded rows are never drawn (the index of member k stays below ``N_k``).

    Args:
        demonstrations: K non-empty ``[N_k]`` TensorDicts with the same keys.

    Keyword Args:
        batch_size: B, expert rows (and KL rows) per member and step.
        seed: seeds the members' sampling generators (member k: ``1000 · seed + k``).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import MemberReplay
        >>> replay = MemberReplay([demos[:10], demos[10:]], batch_size=4, seed=0)    # K = 2 members
        >>> batch = replay.sample()
        >>> batch.batch_size, batch["expert"].batch_size
        (torch.Size([2]), torch.Size([2, 4]))
        >>> set(batch["expert", "traj_id"][1].tolist()) <= set(demos[10:]["traj_id"].tolist())   # member 1's rows only
        True
    """

    def __init__(self, demonstrations: Sequence[TensorDictBase], *, batch_size: int = 64, seed: int = 0):
        if len(demonstrations) == 0:
            raise ValueError("MemberReplay needs at least one member's demonstrations")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        keys = None
        for k, demos in enumerate(demonstrations):
            if demos.batch_dims != 1 or demos.batch_size.numel() == 0:
                raise ValueError(f"member {k}: demonstrations must be a non-empty [N] TensorDict, "
                                 f"got batch_size={tuple(demos.batch_size)}")
            member_keys = set(demos.exclude(*_DROPPED_KEYS).keys(True, True))
            if keys is None:
                keys = member_keys
            elif member_keys != keys:
                raise ValueError(f"member {k}'s demonstrations have keys {sorted(map(str, member_keys ^ keys))} "
                                 "that member 0's do not share (or the reverse)")
        self.batch_size = batch_size
        self.sizes = torch.tensor([d.batch_size[0] for d in demonstrations])
        longest = int(self.sizes.max())
        self.storage = torch.stack([pad(d.exclude(*_DROPPED_KEYS), [0, longest - d.batch_size[0]])
                                    for d in demonstrations])  # [K, N_max]
        self.generators = [torch.Generator().manual_seed(1000 * seed + k) for k in range(len(demonstrations))]
        self._members = torch.arange(len(demonstrations)).unsqueeze(-1)  # [K, 1]
        self._kl_weight = (self.sizes.float() / batch_size).unsqueeze(-1).expand(-1, batch_size)

    @property
    def num_members(self) -> int:
        return self.sizes.numel()

    def sample(self) -> TensorDict:
        """``TensorDict(expert=[K, B], kl=[K, B], batch_size=[K])``."""
        k, b = self.num_members, self.batch_size
        # the expert rows, then the KL rows: the draws TorchRL's RandomSampler makes for a QVIRLReplay with
        # this member's generator, so a run gives the same rows as K QVIRLReplays seeded 1000 · seed + k
        index = torch.stack([torch.cat([torch.randint(n, (b,), generator=g), torch.randint(n, (b,), generator=g)])
                             for n, g in zip(self.sizes.tolist(), self.generators)])  # [K, 2B], member k's < N_k
        rows = self.storage[self._members, index]  # [K, 2B]
        expert, kl = rows.split([b, b], dim=1)
        kl = kl.set("kl_weight", self._kl_weight.clone()).set("source", torch.zeros(k, b, dtype=torch.long))
        return TensorDict(expert=expert, kl=kl, batch_size=[k])

    def state_dict(self) -> dict:
        """The members' sampling RNG states (the data itself is rebuilt from the demonstrations)."""
        return {"generators": [g.get_state() for g in self.generators], "sizes": self.sizes.clone()}

    def load_state_dict(self, state: dict) -> None:
        if not torch.equal(state["sizes"], self.sizes):
            raise ValueError(f"checkpoint member sizes {state['sizes'].tolist()} != these demonstrations' "
                             f"{self.sizes.tolist()}")
        for g, g_state in zip(self.generators, state["generators"]):
            g.set_state(g_state)
