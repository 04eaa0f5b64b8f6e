"""Atomic writes (results, tables, plots, checkpoints, demonstration pools): a failure or a SIGKILL
during a write leaves the previous file whole."""
from __future__ import annotations

import json
import os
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

    atomic_directory(target, fill("one"))
    atomic_directory(target, fill("two"))
    assert (target / "a.bin").read_text() == "two"

    def broken(d: Path):
        (d / "a.bin").write_text("half")
        raise OSError("killed")

    with pytest.raises(OSError, match="killed"):
        atomic_directory(target, broken)
    assert (target / "a.bin").read_text() == "two"
    assert _leftovers(tmp_path) == []
