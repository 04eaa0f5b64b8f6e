"""The public names of the package: what ``torchrl_qvirl`` and each of its subpackages export (``__all__``),
shared by the doctest run (``tests/test_doctests.py``) and the API-documentation checks
(``tests/test_api_docs.py``)."""
from __future__ import annotations

import importlib
import inspect
import pkgutil

import torchrl_qvirl


def packages() -> list[str]:
    """``torchrl_qvirl`` and its direct subpackages (the ones with an ``__init__``)."""
    return ["torchrl_qvirl"] + sorted(f"torchrl_qvirl.{m.name}" for m in pkgutil.iter_modules(torchrl_qvirl.__path__)
                                      if m.ispkg)


def exports() -> dict[str, object]:
    """``{"package.name": object}`` for every name of every package's ``__all__``."""
    out = {}
    for package in packages():
        module = importlib.import_module(package)
        for name in getattr(module, "__all__", ()):
            out[f"{package}.{name}"] = getattr(module, name)
    return out


def documented_objects() -> dict[str, object]:
    """The exported classes and functions, each once (re-exports share the object), under its first name:
    the ones that need a docstring with an ``Examples:`` block. Constants and modules are left out."""
    seen, out = set(), {}
    for name, obj in exports().items():
        if (inspect.isclass(obj) or inspect.isfunction(obj)) and id(obj) not in seen:
            seen.add(id(obj))
            out[name] = obj
    return out


def defining_modules() -> list[str]:
    """The modules that define an exported class or function: the modules whose doctests ``make test`` runs."""
    return sorted({obj.__module__ for obj in documented_objects().values()})


def resolves(name: str) -> bool:
    """Whether the dotted name ``torchrl_qvirl.x.y`` imports: the longest importable module prefix, then
    attributes (classes, functions, methods, constants) for the rest."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False
