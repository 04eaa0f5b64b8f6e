"""Atomic writes of results, tables, plots, checkpoints and demonstration pools.

A crash (or SIGKILL) during a write leaves either the previous file or the new one, never a torn
file: the content goes to a temporary file in the same folder, is flushed and fsync'ed, and replaces
the target with ``os.replace`` (atomic on POSIX), after which the folder entry is fsync'ed too.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_json", "atomic_torch_save", "atomic_savefig",
           "atomic_directory"]


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some filesystems do not open folders
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a temporary binary file next to ``path`` and move it onto ``path``.

    The folder is created if needed. If ``write`` raises, ``path`` is untouched and the temporary
    file is removed. Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically. The whole text is built first, so an object
    that does not serialise raises before anything is written."""
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save(obj, path)`` atomically."""
    import torch

    return atomic_write(path, lambda f: torch.save(obj, f))


def atomic_savefig(fig, path: str | Path, **savefig_kwargs) -> Path:
    """``fig.savefig(path)`` atomically (the format is taken from ``path``'s suffix)."""
    path = Path(path)
    fmt = savefig_kwargs.pop("format", path.suffix.lstrip(".") or None)
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, **savefig_kwargs))


def atomic_directory(path: str | Path, fill: Callable[[Path], Any]) -> Path:
    """Build a folder with ``fill(tmp_dir)`` next to ``path`` and swap it in for ``path``.

    ``os.replace`` cannot replace a non-empty folder, so an existing ``path`` is first renamed
    aside and removed after the swap: a crash leaves the old folder, the new one, or the old one
    under a ``.<name>.old-*`` name that the next call removes; never a half-written ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*"):
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.new-", dir=path.parent))
    try:
        fill(tmp)
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path
