"""Fig. 2-like report of the classic-control sweep, and the reference returns it is read against."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

from torchrl_qvirl.envs.classic_control import check_classic_env_name
from torchrl_qvirl.paper.tables import PAPER_TARGETS, PAPER_TRAJECTORY_COUNTS
from torchrl_qvirl.record.plots import save_figure
from torchrl_qvirl.record.stats import nested_bootstrap_ci

__all__ = ["CLASSIC_CONTROL_RETURNS", "classic_control_references", "summarise_classic_control",
           "classic_control_markdown", "plot_classic_control"]

#: Reference returns per classic-control env, measured here as means over 100 episodes (``evaluate_policy``
#: seed 100_000): ``expert_return``, the greedy DQN checkpoint ``experts/<env>.pt`` (``results/experts/<env>.json``;
#: std 0.0 / 13.58 / 36.52); ``random_return``, ``UniformRandomPolicy`` (``results/experts/random_returns.json``;
#: std 10.36 / 17.73 / 104.83); ``target_return``, the expert level aimed at (the paper's Sec. 4.1 PPO experts).
CLASSIC_CONTROL_RETURNS: dict[str, dict[str, float]] = {
    "CartPole-v1": {"expert_return": 500.0, "random_return": 21.68, "target_return": 500.0},
    "Acrobot-v1": {"expert_return": -79.85, "random_return": -497.75, "target_return": -85.0},
    "LunarLander-v2": {"expert_return": 271.19, "random_return": -184.29, "target_return": 200.0},
}


def classic_control_references(name: str) -> dict:
    """The ``references`` entry of a classic-control results file for env ``name``: its
    :class:`~torchrl_qvirl.envs.ClassicControlSpec` fields and its :data:`CLASSIC_CONTROL_RETURNS`
    (NaN written as None, for JSON).

    Examples:
        >>> from torchrl_qvirl.paper import classic_control_references
        >>> ref = classic_control_references("CartPole-v1")
        >>> ref["obs_dim"], ref["prior_scale"], ref["expert_return"], ref["random_return"]
        (4, 1.0, 500.0, 21.68)
    """
    ref = check_classic_env_name(name).to_dict() | CLASSIC_CONTROL_RETURNS[name]
    return {k: (None if v != v else v) for k, v in ref.items()}

#: Mean returns at 1/3/7/10/15 trajectories read from the paper's Fig. 2 and
#: ValueWalk's notebook (None: no number quoted).


def summarise_classic_control(results: dict, level: float = 0.9) -> dict:
    """{env: {method: [(n_traj, mean, low, high), ...]}} with nested-bootstrap intervals.

    Examples:
        >>> results = {"records": [
        ...     {"env": "CartPole-v1", "method": "qvirl", "n_traj": n, "returns": returns}
        ...     for n, returns in ((1, [480.0, 500.0]), (1, [490.0, 500.0]), (3, [500.0, 500.0]))],
        ...     "references": {"CartPole-v1": {"expert_return": 500.0, "random_return": 22.0}}}
        >>> from torchrl_qvirl.paper import summarise_classic_control
        >>> rows = summarise_classic_control(results)["CartPole-v1"]["qvirl"]   # (n_traj, mean, low, high)
        >>> [(n, mean) for n, mean, low, high in rows]
        [(1, 492.5), (3, 500.0)]
    """
    groups = defaultdict(list)
    for r in results["records"]:
        groups[(r["env"], r["method"], r["n_traj"])].append(r["returns"])
    summary: dict = defaultdict(lambda: defaultdict(list))
    for (env, method, n), returns in sorted(groups.items()):
        summary[env][method].append((n, *nested_bootstrap_ci(returns, level=level)))
    return {env: dict(methods) for env, methods in summary.items()}


def classic_control_markdown(results: dict, level: float = 0.9) -> str:
    """Markdown table: mean return [nested-bootstrap interval] per env × method × number of
    trajectories, with the models per cell, and the quoted targets (:data:`PAPER_TARGETS`) beside.

    Examples:
        >>> results = {"records": [
        ...     {"env": "CartPole-v1", "method": "qvirl", "n_traj": n, "returns": returns}
        ...     for n, returns in ((1, [480.0, 500.0]), (1, [490.0, 500.0]), (3, [500.0, 500.0]))],
        ...     "references": {"CartPole-v1": {"expert_return": 500.0, "random_return": 22.0}}}
        >>> from torchrl_qvirl.paper import classic_control_markdown
        >>> table = classic_control_markdown(results)
        >>> table.splitlines()[0]
        '| env | method | 1 traj | 3 traj |'
        >>> "| CartPole-v1 | expert / random return | 500.0 / 22.0 |" in table
        True
        >>> "| CartPole-v1 | target: bc | 175 | 311 |" in table      # the paper's values under the columns shown
        True
    """
    summary = summarise_classic_control(results, level=level)
    counts = defaultdict(int)
    for r in results["records"]:
        counts[(r["env"], r["method"], r["n_traj"])] += 1
    sizes = sorted({r["n_traj"] for r in results["records"]})
    lines = [f"| env | method | {' | '.join(f'{n} traj' for n in sizes)} |", "|---|---|" + "---|" * len(sizes)]
    for env, methods in summary.items():
        for method, rows in methods.items():
            cells = {n: f"{mean:.0f} [{low:.0f}, {high:.0f}] ({counts[(env, method, n)]})" for n, mean, low, high in rows}
            lines.append(f"| {env} | {method.upper()} | " + " | ".join(cells.get(n, "–") for n in sizes) + " |")
        ref = results.get("references", {}).get(env, {})
        if ref.get("expert_return") is not None:
            lines.append(f"| {env} | expert / random return | {ref['expert_return']:.1f} / {ref.get('random_return', float('nan')):.1f} |")
        for name, target in PAPER_TARGETS.get(env, {}).items():  # a list: one value per Fig. 2 count, under its column
            by_count = dict(zip(PAPER_TRAJECTORY_COUNTS, target)) if isinstance(target, list) else None
            values = " | ".join(str(by_count.get(n, "–")) for n in sizes) if by_count is not None else target
            lines.append(f"| {env} | target: {name} | {values} |")
    return "\n".join(lines) + f"\n\nCells: mean return [{level:.0%} nested bootstrap] (trained models).\n"


def plot_classic_control(results: dict, path: str | Path) -> Path:
    """Fig. 2-like PNG at ``path``: per env, the mean return against the number of trajectories for each
    method with its nested-bootstrap band, and the expert's and a random policy's returns as lines
    (``results["references"]``); returns the path written.

    Examples:
        >>> results = {"records": [
        ...     {"env": "CartPole-v1", "method": "qvirl", "n_traj": n, "returns": returns}
        ...     for n, returns in ((1, [480.0, 500.0]), (1, [490.0, 500.0]), (3, [500.0, 500.0]))],
        ...     "references": {"CartPole-v1": {"expert_return": 500.0, "random_return": 22.0}}}
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.paper import plot_classic_control
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = plot_classic_control(results, Path(folder) / "fig2.png")
        ...     path.name, path.stat().st_size > 0
        ('fig2.png', True)
    """
    summary = summarise_classic_control(results)
    envs = list(summary)
    fig = Figure(figsize=(5 * len(envs), 4))
    axes = fig.subplots(1, len(envs), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for method, rows in summary[env].items():
            n, mean, low, high = zip(*rows)
            ax.plot(n, mean, marker="o", label=method.upper())
            ax.fill_between(n, low, high, alpha=0.2)
        ref = results["references"][env]
        for key, style in (("expert_return", "k--"), ("random_return", "k:")):
            if ref.get(key) is not None and ref[key] == ref[key]:  # known, not NaN
                ax.axhline(ref[key], color="k", linestyle=style[1:], linewidth=1, label=key.split("_")[0])
        ax.set_title(env)
        ax.set_xlabel("demonstration trajectories")
        ax.set_ylabel("mean return (90% nested bootstrap)")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
