"""Reading the loss's input entries: a missing key is an error that names it (tensordict returns None)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["get_entry"]


def get_entry(td: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
    """``td[key]``, or a KeyError that names the missing key and the ``what`` batch."""
    value = td.get(key, default=None)
    if value is None:
        raise KeyError(f"QVIRLLoss: the {what} batch has no entry {key!r} (keys: {list(td.keys(True, True))})")
    return value
