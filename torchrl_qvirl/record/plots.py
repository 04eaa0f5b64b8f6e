"""Figures in the style of the paper (Fig. 4: posterior pdfs over MCMC histograms)."""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

from torchrl_qvirl.record.atomic import atomic_savefig

__all__ = ["plot_gridworld_posterior", "save_figure"]


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` (a ``matplotlib.figure.Figure``) to ``path`` atomically, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savefig(fig, path, dpi=dpi)
    return path

#: Histogram bins and pdf resolution of the gridworld figure.
HIST_BINS = 40
PDF_POINTS = 200


def _panel(fig, grid, title, locs, scales, ref_samples, ref_locs, ref_scales, grid_shape):
    rows, cols = grid_shape
    axes = grid.subgridspec(rows, cols, wspace=0.35, hspace=0.5).subplots()
    for s, ax in enumerate(np.asarray(axes).reshape(-1)):
        mu, sd = float(locs[s]), max(float(scales[s]), 1e-6)
        lo, hi = mu - 4 * sd, mu + 4 * sd
        if ref_samples is not None:
            x = np.asarray(ref_samples)[:, s]
            lo, hi = min(lo, np.quantile(x, 0.001)), max(hi, np.quantile(x, 0.999))
            ax.hist(x, bins=HIST_BINS, range=(lo, hi), density=True, color="0.75", label="MCMC")
        elif ref_locs is not None:
            rm, rs = float(ref_locs[s]), max(float(ref_scales[s]), 1e-6)
            lo, hi = min(lo, rm - 4 * rs), max(hi, rm + 4 * rs)
            xs = np.linspace(lo, hi, PDF_POINTS)
            ax.plot(xs, np.exp(-0.5 * ((xs - rm) / rs) ** 2) / (rs * math.sqrt(2 * math.pi)), "k--", label="MCMC N(mean, std)")
        xs = np.linspace(lo, hi, PDF_POINTS)
        ax.plot(xs, np.exp(-0.5 * ((xs - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), "C0", label="QVIRL")
        ax.set_title(f"s={s}", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_yticks([])
    fig.text(grid.get_position(fig).x0, grid.get_position(fig).y1 + 0.01, title, fontsize=10)
    return axes


def plot_gridworld_posterior(
    path: str | Path,
    value_loc: Sequence[float],
    value_scale: Sequence[float],
    reward_loc: Sequence[float],
    reward_scale: Sequence[float],
    *,
    reference: dict | None = None,
    grid_shape: tuple[int, int] = (3, 3),
    title: str = "",
) -> Path:
    """Fig. 4-like plot: per state, the QVIRL Gaussian pdf of V(s) (left) and R(s) (right) over the
    MCMC reference (histogram of ``reference["value_samples"]``/``["reward_samples"]`` ``[K, S]``, or
    a dashed Gaussian of ``reference["value_loc"]``/``["value_scale"]`` etc. when no samples).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.record import plot_gridworld_posterior
        >>> value_loc, value_scale = [float(s) for s in range(9)], [1.0] * 9          # QVIRL's V(s) and R(s) per state
        >>> reward_loc, reward_scale = [0.0] * 9, [2.0] * 9
        >>> reference = {"value_loc": value_loc, "value_scale": [1.5] * 9, "reward_loc": reward_loc, "reward_scale": [2.5] * 9}
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = plot_gridworld_posterior(Path(folder) / "d2.png", value_loc, value_scale, reward_loc, reward_scale,
        ...                                     reference=reference, title="QVIRL vs a reference")
        ...     path.name, path.stat().st_size > 0
        ('d2.png', True)
    """
    reference = reference or {}
    fig = Figure(figsize=(11, 5))
    outer = fig.add_gridspec(1, 2, wspace=0.15, top=0.85)
    for col, (name, locs, scales) in enumerate(
        (("value", value_loc, value_scale), ("reward", reward_loc, reward_scale))
    ):
        axes = _panel(
            fig, outer[col], f"{name} posterior per state", locs, scales,
            reference.get(f"{name}_samples"), reference.get(f"{name}_loc"), reference.get(f"{name}_scale"),
            grid_shape,
        )
    handles, labels = np.asarray(axes).reshape(-1)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    return save_figure(fig, path)
