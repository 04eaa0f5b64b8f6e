"""Reports of an expert's training run (``recipes/train_expert.py``): its training curve over the run's processes."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

from torchrl_qvirl.record.plots import save_figure

__all__ = ["count_training_processes", "plot_training_curve"]


def count_training_processes(history: Sequence[dict]) -> int:
    """How many processes a resumed run's periodic evaluations came from (resumes + 1): each row's
    ``wall_s`` counts from its process's start, so a new process begins wherever it falls.

    Examples:
        >>> from torchrl_qvirl.record import count_training_processes
        >>> history = [{"wall_s": 10.0}, {"wall_s": 20.0}, {"wall_s": 5.0}, {"wall_s": 15.0}]   # resumed once
        >>> count_training_processes(history)
        2
    """
    walls = [float(h["wall_s"]) for h in history]
    return 1 + sum(1 for a, b in zip(walls, walls[1:]) if b < a) if walls else 0


def plot_training_curve(history: Sequence[dict], path: str | Path, title: str,
                        selected_at: int | None = None, final: tuple[float, float] | None = None) -> Path:
    """The periodic evaluations' mean return against the frames collected (``history`` rows
    ``{"frames", "mean"}``), the selected weights' frame marked and their final evaluation
    (mean, std) drawn as a band there; written to ``path`` (PNG).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.record import plot_training_curve
        >>> history = [{"frames": 1000, "mean": 20.0}, {"frames": 2000, "mean": 180.0}, {"frames": 3000, "mean": 500.0}]
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = plot_training_curve(history, Path(folder) / "curve.png", "CartPole-v1", selected_at=3000,
        ...                                final=(498.0, 4.0))
        ...     path.name, path.stat().st_size > 0
        ('curve.png', True)
    """
    if not history:
        raise ValueError("no periodic evaluations to plot")
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([h["frames"] for h in history], [h["mean"] for h in history], lw=1.2, label="periodic evaluation")
    if selected_at is not None:
        ax.axvline(selected_at, color="grey", ls=":", lw=1, label=f"selected ({selected_at} frames)")
    if final is not None and selected_at is not None:
        ax.errorbar([selected_at], [final[0]], yerr=[final[1]], fmt="o", color="C3", capsize=3,
                    label=f"final evaluation {final[0]:.0f} ± {final[1]:.0f}")
    ax.set_xlabel("frames")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)
