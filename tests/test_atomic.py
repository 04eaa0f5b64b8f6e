"""Atomic writes (results, tables, plots, checkpoints, demonstration pools): a failure or a SIGKILL
during a write leaves the previous file whole."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from torchrl_qvirl.record.atomic import (atomic_directory, atomic_savefig, atomic_torch_save, atomic_write,
                                         atomic_write_json, atomic_write_text)

OLD = {"table": {"QVIRL": [1.0, 2.0]}, "note": "x" * 3000}


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.startswith(".")]


def test_json_round_trip_and_no_temporary_left(tmp_path):
    path = atomic_write_json(tmp_path / "sub" / "r.json", OLD)
    assert json.loads(path.read_text()) == OLD
    assert _leftovers(path.parent) == []


def test_a_failing_writer_keeps_the_previous_file(tmp_path):
    path = atomic_write_json(tmp_path / "r.json", OLD)

    def torn(f):
        f.write(b'{"table": {"QV')  # half a JSON, then the crash
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        atomic_write(path, torn)
    assert json.loads(path.read_text()) == OLD
    assert _leftovers(tmp_path) == []
    with pytest.raises(TypeError):  # not serialisable: raises before anything is written
        atomic_write_json(path, {"a": object()})
    assert json.loads(path.read_text()) == OLD


def test_sigkill_during_the_write_keeps_the_previous_file(tmp_path):
    path = atomic_write_json(tmp_path / "r.json", OLD)
    ready = tmp_path / "ready"
    child = textwrap.dedent(f"""
        import os, time
        from pathlib import Path
        import torchrl_qvirl.record.atomic as atomic
        def stalled_fsync(fd):                 # the new content is half on disk: stop here
            Path({str(ready)!r}).write_text("1")
            time.sleep(60)
        atomic.os.fsync = stalled_fsync
        atomic.atomic_write_text({str(path)!r}, '{{"table": ' + 'y' * 100000)
    """)
    proc = subprocess.Popen([sys.executable, "-c", child])
    try:
        deadline = time.time() + 60
        while not ready.exists():
            assert proc.poll() is None and time.time() < deadline, "the writer did not start"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert json.loads(path.read_text()) == OLD  # a plain write_text would have left a torn file
    atomic_write_text(path, "after")  # the stale temporary does not block the next write
    assert path.read_text() == "after"


def test_torch_save_and_savefig(tmp_path):
    import matplotlib.figure
    import torch

    p = atomic_torch_save({"w": torch.arange(3)}, tmp_path / "c.pt")
    assert torch.equal(torch.load(p)["w"], torch.arange(3))
    fig = matplotlib.figure.Figure()
    fig.subplots().plot([0, 1], [1, 0])
    png = atomic_savefig(fig, tmp_path / "f.png", dpi=50)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_directory_swap_and_failed_fill(tmp_path):
    target = tmp_path / "pool"

    def fill(content):
        def _fill(d: Path):
            (d / "a.bin").write_text(content)
        return _fill

    atomic_directory(target, fill("one"), kind="test")
    atomic_directory(target, fill("two"), kind="test")  # its own kind: replaced
    assert (target / "a.bin").read_text() == "two"

    def broken(d: Path):
        (d / "a.bin").write_text("half")
        raise OSError("killed")

    with pytest.raises(OSError, match="killed"):
        atomic_directory(target, broken, kind="test")
    assert (target / "a.bin").read_text() == "two"
    assert _leftovers(tmp_path) == []


@pytest.fixture(params=[0o022, 0o077], ids=["umask022", "umask077"])
def umask(request):
    """The process umask set to the parameter for the test, restored after it."""
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return path.stat().st_mode & 0o777


def test_written_files_and_folders_follow_the_umask(tmp_path, umask):
    """mkstemp/mkdtemp make 0600/0700; the library's files and folders get what open()/os.mkdir give."""
    import torch

    def fill(d: Path):
        (d / "sub").mkdir()
        (d / "sub" / "a").write_text("a")

    text = atomic_write_text(tmp_path / "r.txt", "x")
    saved = atomic_torch_save({"w": torch.zeros(2)}, tmp_path / "w.pt")
    folder = atomic_directory(tmp_path / "d", fill)
    open(tmp_path / "plain", "w").close()
    os.mkdir(tmp_path / "plain_dir")
    file_mode, dir_mode = _mode(tmp_path / "plain"), _mode(tmp_path / "plain_dir")
    assert file_mode == 0o666 & ~umask and dir_mode == 0o777 & ~umask
    assert {_mode(p) for p in (text, saved, folder / "sub" / "a")} == {file_mode}
    assert {_mode(folder), _mode(folder / "sub")} == {dir_mode}
    # the digest files too
    ckpt = atomic_torch_save({"w": torch.zeros(2)}, tmp_path / "c.pt", digest=True)
    pool = atomic_directory(tmp_path / "p", fill, kind="test")
    assert {_mode(p) for p in (ckpt, tmp_path / "c.pt.sha256", pool / "digests.json")} == {file_mode}
    assert _mode(pool) == dir_mode
    os.chmod(text, 0o640)
    atomic_write_text(text, "y")  # like open("w") on an existing file: its mode is kept
    assert _mode(text) == 0o640


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_only_the_librarys_temporaries_of_dead_writers_are_swept(tmp_path):
    target = tmp_path / "m"
    backup = tmp_path / ".m.backup"  # the user's: must survive
    backup.mkdir()
    (backup / "keep.txt").write_text("mine")
    (tmp_path / ".m.old").write_text("mine too")
    dead, alive = _dead_pid(), os.getpid()
    stale_dir = tmp_path / f".m.qvirl-new-{dead}-abc123"  # a writer SIGKILLed mid-swap
    stale_dir.mkdir()
    stale_file = tmp_path / f".m.qvirl-{dead}-xyz.tmp"
    stale_file.write_text("torn")
    running = tmp_path / f".m.qvirl-new-{alive}-def456"  # a live writer's: not ours to remove
    running.mkdir()
    atomic_directory(target, lambda d: (d / "a").write_text("a"))
    atomic_write_text(tmp_path / "m2", "x")
    assert (backup / "keep.txt").read_text() == "mine" and (tmp_path / ".m.old").read_text() == "mine too"
    assert not stale_dir.exists() and not stale_file.exists() and running.exists()
    assert (target / "a").read_text() == "a"


def test_atomic_directory_refuses_what_it_did_not_write(tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"user: holds files that are not a test this library wrote"):
        atomic_directory(user, lambda d: (d / "a").write_text("a"), kind="test")
    assert (user / "notes.txt").read_text() == "mine"
    plain = tmp_path / "plain"
    plain.write_text("mine")
    with pytest.raises(FileExistsError, match=r"plain: a file is there"):
        atomic_directory(plain, lambda d: (d / "a").write_text("a"), kind="test")
    assert plain.read_text() == "mine"
    atomic_directory(plain, lambda d: (d / "a").write_text("a"), kind="test", overwrite=True)
    assert (plain / "a").read_text() == "a"


def test_a_full_disk_says_so_and_names_the_target(tmp_path):
    """ENOSPC surfaces from torch.save as an OSError raised while handling torch's own RuntimeError
    ("unexpected pos"); the error says the disk is full and names the file being written."""
    import errno

    import torch

    path = atomic_write_json(tmp_path / "checkpoint.pt", OLD)

    def write(f):
        with open("/dev/full", "wb") as full:  # the kernel's ENOSPC, as from a full disk
            torch.save({"w": torch.zeros(10_000)}, full)

    with pytest.raises(OSError) as err:
        atomic_write(path, write)
    assert err.value.errno == errno.ENOSPC
    assert "the disk is full" in str(err.value) and str(path) in str(err.value)
    assert err.value.__suppress_context__  # not buried under torch's chained RuntimeError
    assert json.loads(path.read_text()) == OLD and _leftovers(tmp_path) == []


def test_file_digest_detects_damage_and_accepts_the_previous_content(tmp_path):
    import torch

    from torchrl_qvirl.record.digests import DigestError, verify_file

    path = atomic_torch_save({"w": torch.arange(4.0)}, tmp_path / "c.pt", digest=True)
    assert verify_file(path)
    first = path.read_bytes()
    atomic_torch_save({"w": torch.arange(5.0)}, path, digest=True)
    path.write_bytes(first)  # a crash after the digest file was written, before the file was moved in
    assert verify_file(path)
    data = bytearray(first)
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DigestError, match=rf"{re.escape(str(path))}: SHA-256 differs"):
        verify_file(path)
