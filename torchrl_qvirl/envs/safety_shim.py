"""Import ``safety_gymnasium`` on Python 3.11: a scoped ``dataclasses.dataclass`` shim.

Why this exists
---------------
safety-gymnasium 1.0.0 (the newest release, and upstream ``main`` when this was written)
declares dataclasses with NumPy-array class defaults, e.g. in
``safety_gymnasium/assets/geoms/goal.py``::

    @dataclass
    class Goal(Geom):
        color: np.array = COLOR['goal']

Python 3.11 rejects any unhashable default (``__hash__ is None``) in ``dataclasses``
("ValueError: mutable default <class 'numpy.ndarray'> for field color is not allowed: use
default_factory"); Python <= 3.10 only rejected ``list``/``dict``/``set``. So on 3.11
``import safety_gymnasium`` fails, and so does ``safety_gymnasium.make(...)``, because the
registry's entry point ``safety_gymnasium.builder:Builder`` (which pulls in the tasks, assets
and bases, where most such dataclasses live) is only imported lazily, at ``make`` time.

What it does
------------
:func:`import_safety_gymnasium` replaces ``dataclasses.dataclass`` while, and only while,
``safety_gymnasium`` *and* ``safety_gymnasium.builder`` are being imported. The replacement
turns every class attribute whose default is an ``np.ndarray`` into
``field(default_factory=...)`` returning a fresh copy (each instance gets its own array,
which is also what the authors meant), then calls the original ``dataclass``. The original
is restored right after, also when the import fails. Later calls return the cached module
and do not touch ``dataclasses`` (idempotent).

Needed for: safety-gymnasium 1.0.0 (the newest release, pinned here) on Python >= 3.11
(checked on 3.11.7; older releases have the same asset dataclasses but were not tried).
Remove once upstream uses ``default_factory``.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from types import ModuleType

import numpy as np

__all__ = ["import_safety_gymnasium", "ndarray_default_dataclass"]

_LOCK = threading.Lock()
#: Modules imported under the shim. ``builder`` is the registry's lazy entry point.
_MODULES = ("safety_gymnasium", "safety_gymnasium.builder")


def _copy_factory(value: np.ndarray):
    def factory() -> np.ndarray:
        return value.copy()

    return factory


def _fix_ndarray_defaults(cls: type) -> type:
    annotations = cls.__dict__.get("__annotations__", {})
    for name in annotations:
        value = cls.__dict__.get(name, dataclasses.MISSING)
        if isinstance(value, np.ndarray):
            setattr(cls, name, dataclasses.field(default_factory=_copy_factory(value)))
    return cls


def ndarray_default_dataclass(original=dataclasses.dataclass):
    """Return a drop-in ``dataclass`` that first converts ``np.ndarray`` defaults to factories.

    Supports both ``@dataclass`` and ``@dataclass(...)`` forms.
    """

    def dataclass(cls=None, /, **kwargs):
        def wrap(c):
            return original(_fix_ndarray_defaults(c), **kwargs)

        if cls is None:
            return wrap
        return wrap(cls)

    dataclass.__wrapped__ = original
    dataclass.__doc__ = original.__doc__
    return dataclass


def import_safety_gymnasium() -> ModuleType:
    """Import and return ``safety_gymnasium`` (with its lazily-imported ``builder``).

    Safe to call any number of times; ``dataclasses.dataclass`` is the original again on
    return (or on any exception).
    """
    if all(m in sys.modules for m in _MODULES):
        return sys.modules["safety_gymnasium"]
    with _LOCK:
        if all(m in sys.modules for m in _MODULES):
            return sys.modules["safety_gymnasium"]
        import importlib

        original = dataclasses.dataclass
        dataclasses.dataclass = ndarray_default_dataclass(original)
        try:
            for name in _MODULES:
                importlib.import_module(name)
        finally:
            dataclasses.dataclass = original
    return sys.modules["safety_gymnasium"]
