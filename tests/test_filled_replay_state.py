"""FilledReplayState: a replay buffer checkpointed by its filled rows only, restored to the same buffer (the
off-policy loop's and QVIRLReplay's sources)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_qvirl.data import FilledReplayState


def _buffer(capacity: int = 50) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=8)


def _rows(start: int, n: int) -> TensorDict:
    x = torch.arange(start, start + n, dtype=torch.float32)
    return TensorDict({"observation": x.unsqueeze(-1).expand(n, 3).clone(),
                       "next": TensorDict({"reward": x.unsqueeze(-1)}, batch_size=[n])}, batch_size=[n])


def _leaves(state: dict):
    return [v for v in state.values() if isinstance(v, torch.Tensor)]


@pytest.mark.parametrize("filled", [13, 50 + 17])  # part of the capacity, and past it (the ring wrapped)
def test_saved_rows_are_the_filled_ones_and_the_restored_buffer_behaves_the_same(filled):
    saved = _buffer()
    saved.extend(_rows(0, filled))
    state = FilledReplayState(saved).state_dict()
    rows = min(filled, 50)
    assert {t.shape[0] for t in _leaves(state["_storage"]["_storage"])} == {rows}  # not the capacity's 50
    restored = _buffer()
    FilledReplayState(restored).load_state_dict(state)
    assert len(restored) == len(saved) == rows
    assert torch.equal(restored[:rows]["next", "reward"], saved[:rows]["next", "reward"])
    torch.manual_seed(3)
    a = saved.sample()
    torch.manual_seed(3)
    b = restored.sample()
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    saved.extend(_rows(1000, 40))  # the writer's cursor is restored: new rows overwrite the same slots
    restored.extend(_rows(1000, 40))
    assert torch.equal(restored[:]["observation"], saved[:]["observation"])


def test_a_full_state_loads_and_a_too_large_one_is_refused():
    saved = _buffer()
    saved.extend(_rows(0, 20))
    restored = _buffer()
    FilledReplayState(restored).load_state_dict(saved.state_dict())  # the uncut state (an older checkpoint)
    assert torch.equal(restored[:20]["observation"], saved[:20]["observation"])
    small = _buffer(capacity=10)
    with pytest.raises(RuntimeError, match="more than this buffer's 10"):
        FilledReplayState(small).load_state_dict(FilledReplayState(saved).state_dict())
