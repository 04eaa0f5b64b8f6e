"""Atomic writes of results, tables, plots, checkpoints and demonstration pools.

A crash (or SIGKILL) during a write leaves either the previous file or the new one, never a torn
file: the content goes to a temporary file in the same folder, is flushed and fsync'ed, and replaces
the target with ``os.replace`` (atomic on POSIX), after which the folder entry is fsync'ed too.

Temporaries are named ``.<name>.qvirl-<pid>-*``; the next write of the same target removes those of
processes that no longer run, and never touches other files. New files and folders get the modes
``open()`` and ``os.mkdir`` give under the umask (a replaced file keeps its mode). A full disk raises
an ``OSError`` (``ENOSPC``) that says so and names the target.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from torchrl_qvirl.record.digests import DIGESTS_FILE, file_sha256, folder_kind, sidecar_path, write_manifest

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_json", "atomic_torch_save", "atomic_savefig",
           "atomic_directory"]

#: Marks the library's temporaries: ``.<name>.qvirl-<pid>-<random>`` (files) and ``.<name>.qvirl-new|old-<pid>-…``.
TEMP_TAG = "qvirl"
_FILE_MODE, _DIR_MODE = 0o666, 0o777


def _umask() -> int:
    """The process's umask, read without changing it where /proc allows (``os.umask`` sets it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _sweep(path: Path) -> None:
    """Remove the temporaries of ``path`` left by processes that were killed mid-write (only the library's names)."""
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.{TEMP_TAG}-(?:new-|old-)?(\d+)-")
    for stale in path.parent.iterdir():
        match = pattern.match(stale.name)
        if match is None or _alive(int(match.group(1))):
            continue
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


def _prefix(path: Path, part: str = "") -> str:
    return f".{path.name}.{TEMP_TAG}-{part}{os.getpid()}-"


def _disk_full(err: BaseException) -> bool:
    """Whether ``err`` or an exception it was raised from or during is ``ENOSPC``."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno == errno.ENOSPC:
            return True
        err = err.__cause__ or err.__context__
    return False


def _full_disk_error(path: Path) -> OSError:
    try:
        free = f"{shutil.disk_usage(path.parent).free / 2**20:.1f} MiB free"
    except OSError:
        free = "free space unknown"
    return OSError(errno.ENOSPC, f"the disk is full: no space left to write {path} ({free} on its filesystem); "
                                 f"the previous {path.name}, if any, is kept")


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


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any], *, digest: bool = False) -> Path:
    """Call ``write(f)`` on a temporary binary file next to ``path`` and move it onto ``path``.

    The folder is created if needed. If ``write`` raises, ``path`` is untouched and the temporary
    file is removed. With ``digest``, ``<path>.sha256`` records the new content's SHA-256 (and the
    previous one, so a crash between the two writes still verifies; see
    :func:`~torchrl_qvirl.record.digests.verify_file`). Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep(path)
    mode = stat.S_IMODE(path.stat().st_mode) if path.is_file() else _FILE_MODE & ~_umask()
    fd, tmp = tempfile.mkstemp(prefix=_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, mode)  # mkstemp makes it 0600
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if digest:
            previous = file_sha256(path) if path.is_file() else None
            atomic_write_json(sidecar_path(path), {"file": path.name, "sha256": file_sha256(tmp), "previous": previous})
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if _disk_full(err):
            raise _full_disk_error(path) from None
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


def atomic_torch_save(obj: Any, path: str | Path, *, digest: bool = False) -> Path:
    """``torch.save(obj, path)`` atomically (with ``<path>.sha256`` when ``digest``, see :func:`atomic_write`)."""
    import torch

    return atomic_write(path, lambda f: torch.save(obj, f), digest=digest)


def atomic_savefig(fig, path: str | Path, **savefig_kwargs) -> Path:
    """``fig.savefig(path)`` atomically (the format is taken from ``path``'s suffix)."""
    path = Path(path)
    fmt = savefig_kwargs.pop("format", path.suffix.lstrip(".") or None)
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, **savefig_kwargs))


def _check_replaceable(path: Path, kind: str | None, legacy_file: str | None) -> None:
    """Refuse to replace what the library did not write at ``path``: a regular file, or a non-empty folder
    without a manifest of ``kind`` (nor, written before manifests existed, a ``legacy_file``)."""
    if not (path.exists() or path.is_symlink()):
        return
    if not path.is_dir():
        raise FileExistsError(f"{path}: a file is there, not a folder this library wrote; "
                              "pass overwrite=True to replace it")
    if not any(path.iterdir()):
        return
    found = folder_kind(path)
    if kind is not None and (found == kind or (found is None and legacy_file and (path / legacy_file).is_file())):
        return
    what = f"its {DIGESTS_FILE} names a {found}" if found is not None else f"no {DIGESTS_FILE}" + (
        f" nor {legacy_file}" if legacy_file else "")
    raise FileExistsError(f"{path}: holds files that are not a {kind or 'folder'} this library wrote ({what}); "
                          "pass overwrite=True to replace the folder and everything in it")


def atomic_directory(path: str | Path, fill: Callable[[Path], Any], *, kind: str | None = None,
                     legacy_file: str | None = None, overwrite: bool = False) -> Path:
    """Build a folder with ``fill(tmp_dir)`` next to ``path`` and swap it in for ``path``.

    ``os.replace`` cannot replace a non-empty folder, so an existing ``path`` is first renamed
    aside and removed after the swap: a crash leaves the old folder, the new one, or the old one
    under a ``.<name>.qvirl-old-<pid>-*`` name that the next call removes; never a half-written ``path``.

    With ``kind`` (e.g. ``"demonstrations"``), the folder gets a :data:`~torchrl_qvirl.record.digests.DIGESTS_FILE`
    of that kind listing every file's SHA-256. Unless ``overwrite``, an existing ``path`` is replaced only
    when it is an empty folder, a folder whose manifest names the same ``kind``, or (written before
    manifests existed) a folder holding ``legacy_file``; anything else (a regular file, another folder)
    raises ``FileExistsError`` and is left as it is."""
    path = Path(path)
    if not overwrite:
        _check_replaceable(path, kind, legacy_file)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep(path)
    tmp = Path(tempfile.mkdtemp(prefix=_prefix(path, "new-"), dir=path.parent))
    try:
        os.chmod(tmp, _DIR_MODE & ~_umask())  # mkdtemp makes it 0700
        fill(tmp)
        if kind is not None:
            write_manifest(tmp, kind)
        old = None
        if path.exists() or path.is_symlink():
            old = Path(tempfile.mkdtemp(prefix=_prefix(path, "old-"), dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if _disk_full(err):
            raise _full_disk_error(path) from None
        raise
    return path
