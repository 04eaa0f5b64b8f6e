"""Where a result came from, written by the code into each result's JSON: the commit, the date, the machine."""
from __future__ import annotations

import datetime
import platform
import subprocess
from pathlib import Path

__all__ = ["provenance"]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance() -> dict:
    """``{"commit", "dirty", "date", "machine", "cpu", "cores", "python", "torch", "torchrl"}`` of this run
    (``commit`` None outside a git checkout; ``dirty``: uncommitted changes to tracked files).

    Examples:
        >>> sorted(provenance())
        ['commit', 'cores', 'cpu', 'date', 'dirty', 'machine', 'python', 'torch', 'torchrl']
    """
    import os

    import torch
    import torchrl

    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": _git("rev-parse", "HEAD"), "dirty": bool(status) if status is not None else None,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": platform.machine(), "cpu": _cpu_model(), "cores": os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__, "torchrl": torchrl.__version__}
