"""Experiment loggers from a recipe's ``logger`` config, through :mod:`torchrl.record.loggers`."""
from __future__ import annotations

import uuid
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

from torchrl_qvirl.record.atomic import atomic_write_text

__all__ = ["make_logger", "LOGGER_BACKENDS", "ScalarRecorder", "persistent_run_id"]

LOGGER_BACKENDS = ("wandb", "csv", "tensorboard", "none")


def make_logger(
    backend: str,
    experiment_name: str,
    *,
    log_dir: str | Path = "logs",
    project: str = "torchrl-qvirl",
    mode: str = "offline",
    config: dict | None = None,
    run_id: str | None = None,
) -> Logger | None:
    """A TorchRL logger. ``backend="wandb"`` runs in ``mode="offline"`` by default (no account or
    network; the run directory lands under ``log_dir/wandb``); ``mode="online"`` uploads.
    ``run_id`` (wandb): the run's id, resumed when it exists (``resume="allow"``), so a run resumed
    from a checkpoint keeps logging into the same wandb run. ``"none"`` returns ``None``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.record import make_logger
        >>> make_logger("none", "run") is None
        True
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     logger = make_logger("csv", "run", log_dir=folder)
        ...     logger.log_scalar("loss", 0.5, step=1)
        ...     sorted(p.name for p in Path(folder).rglob("*.csv"))
        ['loss.csv']
    """
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger backend must be one of {LOGGER_BACKENDS}, got {backend!r}")
    if backend == "none":
        return None
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if backend == "wandb":
        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"wandb mode must be offline, online or disabled, got {mode!r}")
        # mode goes to wandb.init directly: WandbLogger(offline=True) sets it too late when wandb
        # was imported earlier in the process (see ENVIRONMENT.md).
        return get_logger("wandb", logger_name=str(log_dir), experiment_name=experiment_name,
                          wandb_kwargs={"mode": mode, "project": project, "config": config or {}, "dir": str(log_dir),
                                        **({"id": run_id, "resume": "allow"} if run_id else {})})
    return get_logger(backend, logger_name=str(log_dir), experiment_name=experiment_name)


def persistent_run_id(directory) -> str:
    """The logger run id kept in ``directory/logger_run_id`` (16 hex characters, made on the first call),
    so a run resumed from the same checkpoint directory logs into the same logger run
    (``make_logger(..., run_id=...)``).

    Examples:
        >>> import tempfile
        >>> from torchrl_qvirl.record import persistent_run_id
        >>> with tempfile.TemporaryDirectory() as d:
        ...     first, again = persistent_run_id(d), persistent_run_id(d)
        >>> first == again, len(first)
        (True, 16)
    """
    path = Path(directory) / "logger_run_id"
    if not path.exists():
        atomic_write_text(path, uuid.uuid4().hex[:16])
    return path.read_text().strip()


class ScalarRecorder:
    """Keeps ``log_scalar(name, value, step)`` calls in memory, so that what a worker process logs
    (:func:`~torchrl_qvirl.trainers.workers.map_in_processes`: an ensemble member's training curves)
    reaches the run's logger in the parent, ``replay(logger)``, with the same names and steps.
    Not a TorchRL ``Logger``: it writes nothing itself and a wandb run cannot be shared across processes.

    Examples:
        >>> from torchrl_qvirl.record import ScalarRecorder
        >>> worker = ScalarRecorder()                     # in a worker process
        >>> worker.log_scalar("train/loss", 0.25, step=10)
        >>> parent = ScalarRecorder()                     # any logger with log_scalar, e.g. the run's
        >>> worker.replay(parent)
        >>> parent.scalars
        [('train/loss', 0.25, 10)]
    """

    def __init__(self):
        self.scalars: list[tuple[str, float, int | None]] = []

    def log_scalar(self, name: str, value, step: int | None = None) -> None:
        self.scalars.append((name, float(value), step))

    def replay(self, logger) -> None:
        """``logger.log_scalar`` of every recorded scalar, in order (nothing when ``logger`` is None)."""
        if logger is not None:
            for name, value, step in self.scalars:
                logger.log_scalar(name, value, step=step)
