"""TorchRL's :class:`~torchrl.objectives.LossModule` conventions shared by :class:`~torchrl_qvirl.QVIRLLoss`
and :class:`~torchrl_qvirl.objectives.AVRILLoss`: flat nested keys, ``vmap_randomness`` of a loss that
samples, and public network-calling methods run under ``deterministic_sampling_mode``."""
from __future__ import annotations

import functools
from collections.abc import Iterable

from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.utils import set_exploration_type

__all__ = ["LossConventionsMixin", "unique_keys", "under_sampling_mode"]


def unique_keys(keys: Iterable[NestedKey]) -> list[NestedKey]:
    """``keys`` unravelled (``("expert", ("agent", "obs"))`` → ``("expert", "agent", "obs")``, ``("a",)`` → ``"a"``,
    as TorchRL builds its losses' ``in_keys``), each once, in first-seen order."""
    out = []
    for key in keys:
        key = unravel_key(key)
        if key not in out:
            out.append(key)
    return out


def under_sampling_mode(method):
    """Run a public method that calls the loss's networks under the loss's ``deterministic_sampling_mode``,
    as TorchRL's ``LossModule`` runs ``forward`` (and its public ``*_loss`` methods)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with set_exploration_type(self.deterministic_sampling_mode):
            return method(self, *args, **kwargs)

    return wrapper


class LossConventionsMixin:
    """``set_keys`` that unravels nested keys, and ``vmap_randomness`` = ``"different"`` for a loss whose
    forward draws random numbers (:meth:`_draws_random_numbers`); otherwise TorchRL's default (``"error"``
    unless a random module such as dropout is found). A value given with ``set_vmap_randomness`` wins."""

    def _draws_random_numbers(self) -> bool:  # overridden by the losses
        return False

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**{name: None if value is None else unravel_key(value) for name, value in kwargs.items()})

    @property
    def vmap_randomness(self):
        if self._vmap_randomness is None and self._draws_random_numbers():
            self._vmap_randomness = "different"
        return super().vmap_randomness

    def _make_vmap(self):
        """No cached vmap callers to rebuild (called by ``set_vmap_randomness``)."""
