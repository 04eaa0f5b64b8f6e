"""SHA-256 digests of the files the library writes, checked on load, so damaged or swapped files raise.

A folder (a demonstration pool, a saved model) holds :data:`DIGESTS_FILE`, the digest of every other
file in it, written with the folder; a single file (a training checkpoint) has a ``<name>.sha256``
file beside it. Files written before digests existed have neither and load unverified.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["DIGESTS_FILE", "DigestError", "file_sha256", "folder_digests", "folder_kind", "write_manifest",
           "verify_folder", "sidecar_path", "verify_file"]

#: The manifest inside a folder written by the library; it also marks the folder as the library's.
DIGESTS_FILE = "digests.json"
DIGESTS_FORMAT = "torchrl_qvirl.digests/1"
SIDECAR_SUFFIX = ".sha256"
_CHUNK = 1 << 20


class DigestError(ValueError):
    """A file's content differs from the digest recorded when the library wrote it (damaged or replaced)."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def folder_digests(folder: str | Path, kind: str) -> dict:
    """The manifest of ``folder``: ``kind`` (what wrote it) and the digest of every file under it but the manifest."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.relative_to(folder).as_posix() != DIGESTS_FILE)
    return {"format": DIGESTS_FORMAT, "kind": kind,
            "sha256": {p.relative_to(folder).as_posix(): file_sha256(p) for p in files}}


def write_manifest(folder: str | Path, kind: str) -> Path:
    """Write ``folder``'s :data:`DIGESTS_FILE` (see :func:`folder_digests`); e.g. for a pool written before
    digests existed, whose other files are left as they are. Returns the manifest's path."""
    path = Path(folder) / DIGESTS_FILE
    path.write_text(json.dumps(folder_digests(folder, kind), indent=1) + "\n")
    return path


def _read_manifest(path: Path) -> dict:
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DigestError(f"{path}: unreadable digest manifest ({type(err).__name__}: {err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DIGESTS_FORMAT or \
            not isinstance(manifest.get("sha256"), dict):
        raise DigestError(f"{path}: not a {DIGESTS_FORMAT} manifest")
    return manifest


def folder_kind(folder: str | Path) -> str | None:
    """The ``kind`` recorded in ``folder``'s manifest, or None without a readable one."""
    try:
        return _read_manifest(Path(folder) / DIGESTS_FILE).get("kind")
    except DigestError:
        return None


def verify_folder(folder: str | Path) -> bool:
    """Check every file listed in ``folder``'s manifest against its digest.

    Returns False when there is no manifest (a folder written before digests existed), True when all match.

    Raises:
        DigestError: naming the first file that is missing or whose digest differs.
    """
    folder = Path(folder)
    manifest_path = folder / DIGESTS_FILE
    if not manifest_path.exists():
        return False
    for name, expected in _read_manifest(manifest_path)["sha256"].items():
        path = folder / name
        if not path.is_file():
            raise DigestError(f"{path}: missing (listed in {manifest_path})")
        if file_sha256(path) != expected:
            raise DigestError(f"{path}: SHA-256 differs from the one recorded in {manifest_path} when it was "
                              "written (the file was damaged, edited or replaced)")
    return True


def sidecar_path(path: str | Path) -> Path:
    """``<path>.sha256``: the digest file of a single file."""
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def verify_file(path: str | Path) -> bool:
    """Check ``path`` against its ``<path>.sha256``.

    The digest file is written before the file is moved into place and also accepts the previous
    content, so a crash between the two writes leaves a file that verifies. Returns False without a
    digest file (written before digests existed), True when the file matches.

    Raises:
        DigestError: naming ``path`` when its digest differs (or the digest file is unreadable).
    """
    path = Path(path)
    side = sidecar_path(path)
    if not side.exists():
        return False
    try:
        record = json.loads(side.read_text())
        accepted = {record["sha256"], record.get("previous")}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as err:
        raise DigestError(f"{side}: unreadable digest file ({type(err).__name__}: {err})") from None
    if file_sha256(path) not in accepted:
        raise DigestError(f"{path}: SHA-256 differs from the one recorded in {side} when it was written "
                          "(the file was damaged or replaced)")
    return True
