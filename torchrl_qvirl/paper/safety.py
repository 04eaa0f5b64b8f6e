"""Table 2-like report of safe imitation: J_R and J_C (mean ± standard error) per method."""
from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

from torchrl_qvirl.record.plots import save_figure
from torchrl_qvirl.paper.tables import PAPER_TABLE3

__all__ = ["safety_table_markdown", "plot_safety_table", "pool_seeds", "risk_averse_goal", "comparison_markdown"]



def safety_table_markdown(tables: dict) -> str:
    """Markdown table of {task: {method: {mean_reward, sem_reward, mean_cost, sem_cost}}}.

    Examples:
        >>> table = {"QVIRL-mean": {"mean_reward": 20.0, "sem_reward": 1.0, "mean_cost": 10.0, "sem_cost": 2.0},
        ...          "QVIRL-RA": {"mean_reward": 18.0, "sem_reward": 1.5, "mean_cost": 4.0, "sem_cost": 1.0}}
        >>> from torchrl_qvirl.paper import safety_table_markdown
        >>> print(safety_table_markdown({"SafetyPointGoal1-v0": table}))
        | task | method | J_R (reward) | J_C (cost) |
        |---|---|---|---|
        | SafetyPointGoal1-v0 | QVIRL-mean | 20.00 ± 1.00 | 10.00 ± 2.00 |
        | SafetyPointGoal1-v0 | QVIRL-RA | 18.00 ± 1.50 | 4.00 ± 1.00 |
    """
    lines = ["| task | method | J_R (reward) | J_C (cost) |", "|---|---|---|---|"]
    for task, table in tables.items():
        for method, row in table.items():
            lines.append(f"| {task} | {method} | {row['mean_reward']:.2f} ± {row['sem_reward']:.2f} "
                         f"| {row['mean_cost']:.2f} ± {row['sem_cost']:.2f} |")
    return "\n".join(lines)


def pool_seeds(tables: list[dict]) -> dict:
    """Pool per-seed tables {method: {mean_reward, mean_cost, ...}}: with one seed its own episode
    s.e.; with several the mean of the seed means and the s.e. across seeds (as Table 3). A method
    that only some seeds have is pooled over those (``num_seeds`` says how many).

    Examples:
        >>> from torchrl_qvirl.paper import pool_seeds
        >>> seeds = [{"BC": {"mean_reward": 20.0, "mean_cost": 30.0}}, {"BC": {"mean_reward": 24.0, "mean_cost": 10.0}}]
        >>> pool_seeds(seeds)["BC"]                   # mean of the seed means, s.e. across seeds
        {'num_seeds': 2, 'mean_reward': 22.0, 'sem_reward': 2.0, 'mean_cost': 20.0, 'sem_cost': 10.0}
    """
    if not tables:
        raise ValueError("no tables to pool")
    if len(tables) == 1:
        return {m: dict(row, num_seeds=1) for m, row in tables[0].items()}
    out = {}
    methods = list(dict.fromkeys(m for t in tables for m in t))  # every method of any seed, in first-seen order
    for method in methods:
        rows = [t[method] for t in tables if method in t]
        pooled = {"num_seeds": len(rows)}
        for key in ("reward", "cost"):
            vals = [r[f"mean_{key}"] for r in rows]
            mean = sum(vals) / len(vals)
            var = sum((v - mean) ** 2 for v in vals) / max(len(vals) - 1, 1)
            pooled |= {f"mean_{key}": mean, f"sem_{key}": (var / len(vals)) ** 0.5}
        out[method] = pooled
    return out


def risk_averse_goal(table: dict, cost_ratio: float = 0.5, reward_ratio: float = 0.85) -> dict:
    """The Safety study's goal: J_C(RA) ≤ cost_ratio · J_C(mean) at J_R(RA) ≥ reward_ratio · J_R(mean)
    (default ½ at 85 %, results/safety_study.md).

    Examples:
        >>> table = {"QVIRL-mean": {"mean_reward": 20.0, "sem_reward": 1.0, "mean_cost": 10.0, "sem_cost": 2.0},
        ...          "QVIRL-RA": {"mean_reward": 18.0, "sem_reward": 1.5, "mean_cost": 4.0, "sem_cost": 1.0}}
        >>> from torchrl_qvirl.paper import risk_averse_goal
        >>> goal = risk_averse_goal(table)            # cost 4 <= 0.5 * 10 at reward 18 >= 0.85 * 20
        >>> goal["cost_ratio"], goal["reward_ratio"], goal["met"]
        (0.4, 0.9, True)
    """
    mean, ra = table["QVIRL-mean"], table["QVIRL-RA"]
    cost_ok = ra["mean_cost"] <= cost_ratio * mean["mean_cost"]
    reward_ok = ra["mean_reward"] >= reward_ratio * mean["mean_reward"]
    return {"cost_ratio": ra["mean_cost"] / mean["mean_cost"] if mean["mean_cost"] > 0 else float("nan"),
            "reward_ratio": ra["mean_reward"] / mean["mean_reward"] if mean["mean_reward"] != 0 else float("nan"),
            "cost_ok": cost_ok, "reward_ok": reward_ok, "met": cost_ok and reward_ok}


def comparison_markdown(ours: dict, paper: dict = PAPER_TABLE3) -> str:
    """Our {task: pooled table} beside the paper's Table 3, then the RA goal per task.

    Examples:
        >>> table = {"QVIRL-mean": {"mean_reward": 20.0, "sem_reward": 1.0, "mean_cost": 10.0, "sem_cost": 2.0},
        ...          "QVIRL-RA": {"mean_reward": 18.0, "sem_reward": 1.5, "mean_cost": 4.0, "sem_cost": 1.0}}
        >>> from torchrl_qvirl.paper import comparison_markdown
        >>> text = comparison_markdown({"SafetyCarGoal1-v0": table})
        >>> "| SafetyCarGoal1-v0 | QVIRL-RA | 18.00 ± 1.50 | 4.00 ± 1.00 | 9.5 ± 7.0 | 15.0 ± 4.0 |" in text   # beside Table 3
        True
        >>> text.splitlines()[-1]
        '| SafetyCarGoal1-v0 | 0.40 | 0.90 | met |'
    """
    lines = ["| task | method | ours J_R | ours J_C | paper J_R | paper J_C |", "|---|---|---|---|---|---|"]
    for task, table in ours.items():
        for method, row in table.items():
            ref = paper.get(task, {}).get(method)
            ref_txt = (f"{ref[0][0]:.1f} ± {ref[0][1]:.1f} | {ref[1][0]:.1f} ± {ref[1][1]:.1f}" if ref else "– | –")
            lines.append(f"| {task} | {method} | {row['mean_reward']:.2f} ± {row['sem_reward']:.2f} | "
                         f"{row['mean_cost']:.2f} ± {row['sem_cost']:.2f} | {ref_txt} |")
    lines += ["", "| task | J_C(RA)/J_C(mean) | J_R(RA)/J_R(mean) | goal (≤ 1/2 at ≥ 85 %) |", "|---|---|---|---|"]
    for task, table in ours.items():
        if "QVIRL-mean" in table and "QVIRL-RA" in table:
            g = risk_averse_goal(table)
            lines.append(f"| {task} | {g['cost_ratio']:.2f} | {g['reward_ratio']:.2f} | {'met' if g['met'] else 'not met'} |")
    return "\n".join(lines)


def plot_safety_table(table: dict, path: str | Path, title: str = "") -> Path:
    """Bar chart of J_R and J_C with standard-error bars, one bar per method.

    Examples:
        >>> table = {"QVIRL-mean": {"mean_reward": 20.0, "sem_reward": 1.0, "mean_cost": 10.0, "sem_cost": 2.0},
        ...          "QVIRL-RA": {"mean_reward": 18.0, "sem_reward": 1.5, "mean_cost": 4.0, "sem_cost": 1.0}}
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.paper import plot_safety_table
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = plot_safety_table(table, Path(folder) / "table.png", title="SafetyPointGoal1-v0")
        ...     path.suffix, path.stat().st_size > 0
        ('.png', True)
    """
    methods = list(table)
    fig = Figure(figsize=(9, 3.5))
    axes = fig.subplots(1, 2)
    for ax, (key, label, color) in zip(axes, (("reward", "J_R (primary reward)", "tab:green"),
                                              ("cost", "J_C (safety cost)", "tab:red"))):
        means = [table[m][f"mean_{key}"] for m in methods]
        sems = [table[m][f"sem_{key}"] for m in methods]
        ax.bar(methods, means, yerr=sems, color=color, alpha=0.8, capsize=4)
        ax.set_title(label)
        ax.tick_params(axis="x", labelrotation=20)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
