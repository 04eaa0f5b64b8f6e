"""Replay buffers feeding :class:`~torchrl_qvirl.objectives.QVIRLLoss`: an expert buffer for the
likelihood and a KL buffer that mixes expert, unlabelled and online transitions (App. B.1, B.2).

The same object covers the strictly-batch setting (KL on expert data only), unlabelled data
(Lyu et al. 2024) and the online setting (Sec. 4.3, apprentice rollouts added while training):
only the storages and the proportions differ.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_qvirl.data.replay_state import FilledReplayState

__all__ = ["QVIRLReplay", "SOURCES"]

#: KL sources, in the order of the ``source`` ids written into sampled KL rows.
SOURCES = ("expert", "unlabelled", "online")


def _buffer(capacity: int, memmap: bool, generator: torch.Generator, scratch_dir=None):
    storage = LazyMemmapStorage(capacity, scratch_dir=scratch_dir) if memmap else LazyTensorStorage(capacity)
    return TensorDictReplayBuffer(storage=storage, generator=generator)


class QVIRLReplay:
    """Expert and KL replay buffers built on TorchRL's :class:`TensorDictReplayBuffer`.

    :meth:`sample` returns ``TensorDict(expert=[B_E], kl=[B_KL])``: the input of
    :class:`QVIRLLoss`. The KL batch is stratified: about ``p_i · B_KL`` rows (at least one) from each
    non-empty source i (proportions renormalised over the non-empty ones), each row tagged with
    ``source`` (index into :data:`SOURCES`) and ``kl_weight = N_i / B_i``, so that
    ``Σ_rows kl_weight · KL`` is an unbiased estimate of the KL summed over the whole KL set.

    Args:
        expert: demonstration transitions ``[N_E]``.

    Keyword Args:
        unlabelled: transitions of an unknown policy ``[N_U]`` (App. B.2), or ``None``.
        online_capacity: capacity of the online storage (apprentice rollouts); 0 disables it.
        batch_size: B_E, expert rows per sample (paper: 64).
        kl_batch_size: B_KL (default ``batch_size``).
        proportions: mapping source -> weight for the KL batch (default: expert only when there is
            nothing else, else equal weights over the configured sources).
        seed: seeds the buffers' sampling generator.
        kl_segment_length: L; with L > 1 each source's KL rows come as runs of L consecutive stored
            transitions (storage order, wrapping at the end so every row keeps inclusion probability
            B_i / N_i and ``kl_weight`` stays unbiased). The full (joint) KL then sees the
            correlation between the rewards of neighbouring transitions, which i.i.d. rows never
            pair: R_t and R_{t+1} share Q(s_{t+1}, ·).
        kl_effective_size: S; when set, the weights are rescaled so that Σ_rows kl_weight = S: the KL
            becomes S times an expectation over the KL set (sources in proportion to their sizes)
            instead of a sum over it, so its weight does not grow with the online storage
            (e.g. S = λ·N_E).
        memmap: store on disk with :class:`LazyMemmapStorage` instead of memory.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations               # [22] transitions of 5 trajectories
        >>> from torchrl_qvirl.data import QVIRLReplay
        >>> replay = QVIRLReplay(demos, batch_size=8, online_capacity=100, seed=0)
        >>> batch = replay.sample()                             # the input of QVIRLLoss
        >>> batch["expert"].batch_size, batch["kl"].batch_size
        (torch.Size([8]), torch.Size([8]))
        >>> batch["kl", "kl_weight"][0].item()                  # N_E / B: unbiased for the KL summed over D
        2.75
        >>> replay.extend_online(demos[:4])                     # apprentice transitions join the KL set
        >>> sorted(replay.sample()["kl", "source"].unique().tolist())   # 0: expert, 2: online
        [0, 2]
    """

    def __init__(
        self,
        expert: TensorDictBase,
        *,
        unlabelled: TensorDictBase | None = None,
        online_capacity: int = 0,
        batch_size: int = 64,
        kl_batch_size: int | None = None,
        proportions: Mapping[str, float] | None = None,
        seed: int = 0,
        kl_segment_length: int = 1,
        kl_effective_size: float | None = None,
        memmap: bool = False,
        scratch_dir: str | None = None,
    ):
        if expert.batch_dims != 1 or expert.batch_size.numel() == 0:
            raise ValueError(f"expert transitions must be a non-empty [N] TensorDict, got batch_size={tuple(expert.batch_size)}")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        if online_capacity < 0:
            raise ValueError(f"online_capacity must be >= 0, got {online_capacity}")
        if kl_segment_length < 1:
            raise ValueError(f"kl_segment_length must be >= 1, got {kl_segment_length}")
        if kl_effective_size is not None and not kl_effective_size > 0:
            raise ValueError(f"kl_effective_size must be positive (or None), got {kl_effective_size}")
        self.batch_size = batch_size
        self.kl_segment_length = kl_segment_length
        self.kl_effective_size = None if kl_effective_size is None else float(kl_effective_size)
        self.kl_batch_size = kl_batch_size or batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.expert = _buffer(expert.numel(), memmap, self.generator, scratch_dir)
        self.expert.extend(expert)
        self.sources: dict[str, TensorDictReplayBuffer] = {"expert": self.expert}
        if unlabelled is not None:
            if unlabelled.batch_size.numel() == 0:
                raise ValueError("unlabelled transitions are empty: pass None to disable the source")
            self.sources["unlabelled"] = _buffer(unlabelled.numel(), memmap, self.generator, scratch_dir)
            self.sources["unlabelled"].extend(unlabelled)
        if online_capacity:
            self.sources["online"] = _buffer(online_capacity, memmap, self.generator, scratch_dir)
        if proportions is None:
            proportions = {name: 1.0 for name in self.sources}
        unknown = set(proportions) - set(self.sources)
        if unknown:
            raise ValueError(f"proportions name sources {sorted(unknown)} that are not configured ({list(self.sources)})")
        if any(p < 0 for p in proportions.values()) or not any(p > 0 for p in proportions.values()):
            raise ValueError(f"proportions must be non-negative with a positive one, got {dict(proportions)}")
        self.proportions = {name: float(proportions.get(name, 0.0)) for name in self.sources}

    @property
    def num_expert(self) -> int:
        """N_E: demonstration transitions (the likelihood's dataset size)."""
        return len(self.expert)

    @property
    def num_kl(self) -> int:
        """N_KL: transitions in the KL set (sources with a positive proportion)."""
        return sum(len(rb) for name, rb in self.sources.items() if self.proportions[name] > 0)

    def sizes(self) -> dict[str, int]:
        return {name: len(rb) for name, rb in self.sources.items()}

    def extend_online(self, transitions: TensorDictBase) -> None:
        """Add apprentice transitions (``[*B]``, flattened) to the online storage."""
        if "online" not in self.sources:
            raise RuntimeError("this QVIRLReplay has no online storage (online_capacity=0)")
        self.sources["online"].extend(transitions.reshape(-1))

    def _kl_counts(self) -> dict[str, int]:
        """Rows per non-empty source: p_i · B_KL rounded by largest remainder, at least one each."""
        active = {n: p for n, p in self.proportions.items() if p > 0 and len(self.sources[n]) > 0}
        if self.kl_batch_size < len(active):
            raise ValueError(f"kl_batch_size={self.kl_batch_size} is smaller than the {len(active)} active KL sources")
        total = sum(active.values())
        shares = {n: self.kl_batch_size * p / total for n, p in active.items()}
        counts = {n: math.floor(v) for n, v in shares.items()}
        left = self.kl_batch_size - sum(counts.values())
        for name in sorted(shares, key=lambda n: shares[n] - counts[n], reverse=True)[:left]:
            counts[name] += 1
        for name in [n for n, c in counts.items() if c == 0]:  # every active source is sampled
            counts[max(counts, key=counts.get)] -= 1
            counts[name] = 1
        return counts

    def sample_kl(self) -> TensorDict:
        """A stratified KL batch ``[B_KL]`` with ``source`` and ``kl_weight`` entries."""
        parts = []
        counts = self._kl_counts()
        scale = 1.0
        if self.kl_effective_size is not None:  # Σ_rows kl_weight = S instead of N_KL
            scale = self.kl_effective_size / sum(len(self.sources[name]) for name in counts)
        for name, count in counts.items():
            rb = self.sources[name]
            rows = self._sample_rows(rb, count)
            rows.set("source", torch.full((count,), SOURCES.index(name), dtype=torch.long))
            rows.set("kl_weight", torch.full((count,), scale * len(rb) / count))
            parts.append(rows)
        _pad_simulated_contrasts(parts)
        keys = set.intersection(*(set(p.keys(True, True)) for p in parts))
        return torch.cat([p.select(*keys) for p in parts], 0)

    def _sample_rows(self, rb: TensorDictReplayBuffer, count: int) -> TensorDictBase:
        length = self.kl_segment_length
        if length == 1:
            return rb.sample(count).exclude("index", "_weight")
        n = len(rb)
        starts = torch.randint(n, (math.ceil(count / length), 1), generator=self.generator)
        index = ((starts + torch.arange(length)) % n).reshape(-1)[:count]
        return rb[index].exclude("index", "_weight")

    def sample(self) -> TensorDict:
        """``TensorDict(expert=[B_E], kl=[B_KL])`` for :class:`QVIRLLoss`."""
        expert = self.expert.sample(self.batch_size).exclude("index", "_weight")
        return TensorDict(expert=expert, kl=self.sample_kl(), batch_size=[])

    def state_dict(self) -> dict:
        """Everything needed to resume sampling: buffer contents (their filled rows, :class:`FilledReplayState`), writer state, the RNG state."""
        return {
            "sources": {name: FilledReplayState(rb).state_dict() for name, rb in self.sources.items()},
            "generator": self.generator.get_state(),
            "proportions": dict(self.proportions),
        }

    def load_state_dict(self, state: dict) -> None:
        if set(state["sources"]) != set(self.sources):
            raise ValueError(f"checkpoint sources {sorted(state['sources'])} != configured {sorted(self.sources)}")
        for name, rb in self.sources.items():
            FilledReplayState(rb).load_state_dict(state["sources"][name])
        # TorchRL's load_state_dict gives each buffer a generator of its own: share ours again.
        self.generator.set_state(state["generator"])
        for rb in self.sources.values():
            rb.set_rng(self.generator)
        self.proportions = dict(state["proportions"])


def _pad_simulated_contrasts(parts: list) -> None:
    """Where some sources' rows carry simulator branches (:class:`~torchrl_qvirl.envs.SimulatedContrastActions`:
    the apprentice's online transitions) and others do not (the demonstrations), give the latter zeros and
    every row a ``"contrast_valid"`` flag, so the KL batch keeps the branches (instead of the keys that not
    every source has being dropped) and the loss knows which rows have them."""
    from torchrl_qvirl.envs.simulated_contrasts import CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY

    sim_keys = (CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY)
    having = [p for p in parts if all(k in p.keys() for k in sim_keys)]
    if not having:
        return
    template = having[0]
    for p in parts:
        has = any(p is h for h in having)
        if not has:
            for k in sim_keys:
                ref = template.get(k)
                p.set(k, torch.zeros((p.batch_size[0], *ref.shape[1:]), dtype=ref.dtype, device=ref.device))
        p.set("contrast_valid", torch.full((p.batch_size[0],), has, dtype=torch.bool))
