"""Checking a recipe's config before any work, reporting every problem at once.

Hydra's plain YAML configs accept anything (``train.iterations=-5``, ``train.lr=abc``,
``methods=[qvirll]``); a recipe would find out after minutes of demonstration generation or training.
Each recipe has one ``check_config(cfg)`` built on :class:`ConfigChecker` and calls it first.
(Hydra structured configs check types but not ranges, list entries or paths, and would duplicate
every YAML default in a dataclass.)
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = ["ConfigError", "ConfigChecker", "SEED_MAX"]

_MISSING = object()

#: Largest seed accepted: numpy's and gymnasium's seeds are integers in [0, 2**32 - 1] (a negative
#: seed passes torch.manual_seed and fails only when an env or a numpy generator is seeded, late).
SEED_MAX = 2**32 - 1
SEED_RULE = f"a seed must be an integer in [0, {SEED_MAX}] (gymnasium and numpy refuse negative seeds)"


class ConfigError(ValueError):
    """A recipe config failed its checks; the message lists every problem, one per line."""


def _get(cfg, key: str):
    node = cfg
    for part in key.split("."):
        try:
            node = node[part]
        except (KeyError, TypeError, AttributeError):
            try:
                node = getattr(node, part)
            except AttributeError:
                return _MISSING
        if node is None and part != key.split(".")[-1]:
            return _MISSING
    return node


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class ConfigChecker:
    """Collects problems of ``cfg`` (an OmegaConf/dict config); :meth:`raise_if_any` raises one
    :class:`ConfigError` listing them all. Each check names the key (dotted), the value and the
    rule; a missing key is a problem unless ``optional=True``."""

    def __init__(self, cfg, recipe: str):
        self.cfg, self.recipe = cfg, recipe
        self.problems: list[str] = []

    def _value(self, key: str, optional: bool):
        value = _get(self.cfg, key)
        if value is _MISSING:
            if not optional:
                self.problems.append(f"{key}: missing")
            return _MISSING
        return value

    def problem(self, message: str) -> None:
        self.problems.append(message)

    def integer(self, key: str, minimum: int | None = None, maximum: int | None = None, optional=False,
                allow_none=False) -> None:
        value = self._value(key, optional)
        if value is _MISSING or (allow_none and value is None):
            return
        self._check_int(key, value, minimum, maximum)

    def _check_int(self, key, value, minimum, maximum) -> bool:
        if not _is_int(value):
            self.problems.append(f"{key}={value!r}: must be an integer")
            return False
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            self.problems.append(f"{key}={value!r}: must be in [{minimum if minimum is not None else '-inf'}, "
                                 f"{maximum if maximum is not None else 'inf'}]")
            return False
        return True

    def number(self, key: str, minimum: float | None = None, maximum: float | None = None, *, open_min=False,
               open_max=False, optional=False, allow_none=False) -> None:
        value = self._value(key, optional)
        if value is _MISSING or (allow_none and value is None):
            return
        if not _is_number(value):
            self.problems.append(f"{key}={value!r}: must be a finite number")
            return
        low_bad = minimum is not None and (value <= minimum if open_min else value < minimum)
        high_bad = maximum is not None and (value >= maximum if open_max else value > maximum)
        if low_bad or high_bad:
            lo = "(" if open_min else "["
            hi = ")" if open_max else "]"
            self.problems.append(f"{key}={value!r}: must be in {lo}{minimum if minimum is not None else '-inf'}, "
                                 f"{maximum if maximum is not None else 'inf'}{hi}")

    def boolean(self, key: str, optional=False) -> None:
        value = self._value(key, optional)
        if value is not _MISSING and not isinstance(value, bool):
            self.problems.append(f"{key}={value!r}: must be true or false")

    def choice(self, key: str, choices: Iterable[Any], optional=False) -> None:
        value = self._value(key, optional)
        choices = list(choices)
        if value is not _MISSING and value not in choices:
            self.problems.append(f"{key}={value!r}: must be one of {choices}")

    def entries(self, key: str, check: Callable[[Any], str | None], *, non_empty=True, optional=False) -> None:
        """``key`` is a list; ``check(entry)`` returns a problem string (or None) for each entry."""
        value = self._value(key, optional)
        if value is _MISSING:
            return
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            self.problems.append(f"{key}={value!r}: must be a list")
            return
        value = list(value)
        if non_empty and not value:
            self.problems.append(f"{key}: must not be empty")
        for i, entry in enumerate(value):
            message = check(entry)
            if message:
                self.problems.append(f"{key}[{i}]={entry!r}: {message}")

    def int_entries(self, key: str, minimum: int | None = None, maximum: int | None = None, optional=False) -> None:
        def check(entry):
            if not _is_int(entry):
                return "must be an integer"
            if (minimum is not None and entry < minimum) or (maximum is not None and entry > maximum):
                return f"must be in [{minimum}, {maximum if maximum is not None else 'inf'}]"
            return None
        self.entries(key, check, optional=optional)

    def seed(self, key: str, optional=False) -> None:
        """``key`` is a seed: an integer in [0, :data:`SEED_MAX`]."""
        value = self._value(key, optional)
        if value is not _MISSING and not (_is_int(value) and 0 <= value <= SEED_MAX):
            self.problems.append(f"{key}={value!r}: {SEED_RULE}")

    def seed_entries(self, key: str, optional=False) -> None:
        """``key`` is a list of seeds, each an integer in [0, :data:`SEED_MAX`]."""
        self.entries(key, lambda s: None if _is_int(s) and 0 <= s <= SEED_MAX else SEED_RULE, optional=optional)

    def valid(self, key: str, check: Callable[[Any], Any], optional=False) -> None:
        """``check(value)`` raises (ValueError/TypeError/...) for a bad value; its message is kept."""
        value = self._value(key, optional)
        if value is _MISSING:
            return
        try:
            check(value)
        except Exception as err:  # noqa: BLE001 -- any failure of the check is a config problem
            self.problems.append(f"{key}={value!r}: {err}")

    def output_file(self, key: str, optional=False) -> None:
        """A path whose folder exists (or can be made) and is writable, and that is not a folder."""
        value = self._value(key, optional)
        if value is _MISSING or value is None:
            return
        path = Path(str(value))
        if path.is_dir():
            self.problems.append(f"{key}={value!r}: is a folder, expected a file path")
            return
        self._writable_folder(key, value, path.parent)

    def output_dir(self, key: str, optional=False) -> None:
        """A folder that exists (or can be made under a writable parent) and is writable."""
        value = self._value(key, optional)
        if value is _MISSING or value is None:
            return
        path = Path(str(value))
        if path.exists() and not path.is_dir():
            self.problems.append(f"{key}={value!r}: is a file, expected a folder")
            return
        self._writable_folder(key, value, path)

    def checkpointing(self) -> None:
        """The recipes' ``checkpoint`` section: ``checkpoint.dir`` (optional, a writable folder) and
        ``checkpoint.every`` (optional, ≥ 1)."""
        self.output_dir("checkpoint.dir", optional=True)
        self.integer("checkpoint.every", 1, optional=True)

    def _writable_folder(self, key, value, folder: Path) -> None:
        existing = folder if str(folder) else Path(".")
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            self.problems.append(f"{key}={value!r}: {existing} is a file, so the folder cannot be made")
        elif not os.access(existing, os.W_OK | os.X_OK):
            self.problems.append(f"{key}={value!r}: {existing} is not writable")

    def no_unknown_keys(self, schema, *, open_sections: Iterable[str] = ("hydra",)) -> None:
        """Every key of the config is a key of ``schema`` (the recipe's default config, a nested mapping):
        a key added with hydra's ``+`` (``+train.iteration=5``) would otherwise be ignored. Each unknown
        key is reported with the nearest valid name. ``open_sections``: dotted sections whose entries are
        free (e.g. a table keyed by task)."""
        import difflib

        open_sections = set(open_sections)

        def walk(node, ref, prefix):
            for key in list(node.keys()):
                dotted = f"{prefix}{key}"
                if dotted in open_sections:
                    continue
                if key not in ref:
                    near = difflib.get_close_matches(str(key), [str(k) for k in ref.keys()], n=1)
                    hint = f" (did you mean {prefix}{near[0]}?)" if near else ""
                    self.problems.append(f"{dotted}: unknown key{hint}")
                    continue
                child, ref_child = node[key], ref[key]
                if hasattr(child, "keys") and hasattr(ref_child, "keys"):
                    walk(child, ref_child, f"{dotted}.")

        def plain(node):  # interpolations left unresolved: a broken one is another check's problem
            try:
                from omegaconf import DictConfig, OmegaConf
            except ImportError:  # plain dicts only
                return node
            return OmegaConf.to_container(node, resolve=False) if isinstance(node, DictConfig) else node

        walk(plain(self.cfg), plain(schema), "")

    def raise_if_any(self) -> None:
        if self.problems:
            lines = "\n".join(f"  - {p}" for p in self.problems)
            raise ConfigError(f"{self.recipe}: {len(self.problems)} config problem(s), nothing was run:\n{lines}")
