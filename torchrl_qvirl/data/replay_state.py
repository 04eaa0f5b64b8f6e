"""A replay buffer's checkpoint state with only the filled rows of its storage.

TorchRL's ``TensorStorage.state_dict`` holds the storage's whole capacity: SAC's 1M-transition
``LazyTensorStorage`` after 50k frames is a 670 MB checkpoint, 95 % zeros, and the Safety recipe's 200k online
storage after 16k frames is mostly zeros too.
"""
from __future__ import annotations

from tensordict import TensorDict, is_tensor_collection
from torchrl.data import LazyMemmapStorage, ReplayBuffer

__all__ = ["FilledReplayState"]


class FilledReplayState:
    """``buffer`` as a checkpointable part (``state_dict`` / ``load_state_dict``) that saves its filled rows only.

    ``state_dict`` is the buffer's own with the in-memory storage cut to its first ``len(storage)`` rows (the
    ring's index order, so the writer's cursor still points where it did); ``load_state_dict`` pads them back to
    the capacity with zeros, as the unfilled rows were, before handing the state to the buffer. The restored buffer
    holds, samples and overwrites as the saved one, and a full (uncut) state, e.g. an older checkpoint's, loads
    unchanged. A memory-mapped storage (its data already on disk) is left as TorchRL saves it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_qvirl.data import FilledReplayState
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(1000))
        >>> _ = buffer.extend(TensorDict(x=torch.arange(10.0), batch_size=[10]))
        >>> state = FilledReplayState(buffer).state_dict()              # 10 rows saved, not 1000
        >>> restored = ReplayBuffer(storage=LazyTensorStorage(1000))
        >>> FilledReplayState(restored).load_state_dict(state)
        >>> len(restored), restored.storage[:10]["x"].tolist() == list(range(10))
        (10, True)
    """

    def __init__(self, buffer: ReplayBuffer):
        self.buffer = buffer

    def _cuts(self) -> bool:
        data = getattr(self.buffer.storage, "_storage", None)
        return not isinstance(self.buffer.storage, LazyMemmapStorage) and is_tensor_collection(data)

    def state_dict(self) -> dict:
        state = self.buffer.state_dict()
        storage = state["_storage"]
        if storage.get("initialized") and self._cuts():
            rows = self.buffer.storage._storage[: int(storage["_len"])]
            state["_storage"] = {**storage, "_storage": rows.clone().state_dict()}
        return state

    def load_state_dict(self, state: dict) -> None:
        storage = state["_storage"]
        if storage.get("initialized") and isinstance(storage.get("_storage"), dict):
            rows = TensorDict().load_state_dict(storage["_storage"], strict=False)
            n, capacity = rows.batch_size[0], int(self.buffer.storage.max_size)
            if n > capacity:
                raise RuntimeError(f"checkpointed replay holds {n} rows, more than this buffer's {capacity}")
            if n < capacity:
                full = rows.new_zeros(capacity)
                full[:n] = rows
                state = {**state, "_storage": {**storage, "_storage": full.state_dict()}}
        self.buffer.load_state_dict(state)
