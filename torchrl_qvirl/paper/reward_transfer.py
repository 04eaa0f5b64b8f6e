"""Reports of the reward-transfer experiment (``recipes/reward_transfer.py``): agents trained on the learned reward."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

from torchrl_qvirl.record.plots import save_figure
from torchrl_qvirl.record.stats import mean_and_sem

__all__ = ["summarise_transfer", "reward_transfer_table", "transfer_goal_met", "plot_reward_transfer"]

#: The goals of the experiment: the agent's true return at least this fraction of the expert's
#: (CartPole-v1), or within this relative distance of it (Acrobot-v1, negative returns).
TRANSFER_GOALS = {"CartPole-v1": ("fraction", 0.95), "Acrobot-v1": ("within", 0.10)}


def transfer_goal_met(env_name: str, true_return: float, expert_return: float) -> bool | None:
    """Whether ``true_return`` meets the env's goal (:data:`TRANSFER_GOALS`); None where none is set.

    Examples:
        >>> from torchrl_qvirl.paper import transfer_goal_met
        >>> transfer_goal_met("CartPole-v1", 480.0, 500.0), transfer_goal_met("Acrobot-v1", -120.0, -80.0)
        (True, False)
        >>> transfer_goal_met("Pendulum-v1", -150.0, -140.0) is None
        True
    """
    kind, value = TRANSFER_GOALS.get(env_name, (None, None))
    if kind == "fraction":
        return true_return >= value * expert_return
    if kind == "within":
        return abs(true_return - expert_return) <= value * abs(expert_return)
    return None


def summarise_transfer(runs: Sequence[dict], *, expert_return: float, random_return: float) -> dict:
    """Mean ± s.e. over seeds of the agents' true return (and of the QVIRL apprentice's), the
    normalised score 100·(return − random)/(expert − random), with the per-seed runs.

    Examples:
        >>> from torchrl_qvirl.paper import summarise_transfer
        >>> runs = [{"seed": s, "true_return": r, "qvirl_apprentice_return": 500.0} for s, r in ((0, 480.0), (1, 500.0))]
        >>> summary = summarise_transfer(runs, expert_return=500.0, random_return=20.0)
        >>> summary["true_return"]["mean"], round(summary["normalised_score"], 2)
        (490.0, 97.92)
    """
    if not runs:
        raise ValueError("summarise_transfer needs at least one run")
    true_mean, true_sem = mean_and_sem([r["true_return"] for r in runs])
    app_mean, app_sem = mean_and_sem([r["qvirl_apprentice_return"] for r in runs])
    norm = lambda x: 100.0 * (x - random_return) / (expert_return - random_return)  # noqa: E731
    return {
        "true_return": {"mean": true_mean, "sem": true_sem, "seeds": len(runs)},
        "normalised_score": norm(true_mean),
        "qvirl_apprentice_return": {"mean": app_mean, "sem": app_sem},
        "expert_return": expert_return,
        "random_return": random_return,
        "runs": list(runs),
    }


def reward_transfer_table(results: dict) -> str:
    """Markdown: per env, the DQN agent trained on the learned reward (true return, mean ± s.e. over
    seeds), the QVIRL apprentice, the expert, and whether the goal is met.

    Examples:
        >>> from torchrl_qvirl.paper import reward_transfer_table, summarise_transfer
        >>> runs = [{"seed": 0, "true_return": 490.0, "qvirl_apprentice_return": 500.0, "learned_return": 12.5,
        ...          "selected_at_frames": 20000}]
        >>> results = {"command": "python recipes/reward_transfer.py",
        ...            "envs": {"CartPole-v1": summarise_transfer(runs, expert_return=500.0, random_return=20.0)}}
        >>> print(reward_transfer_table(results).splitlines()[4])
        | CartPole-v1 | 490.0 ± 0.0 (1 seeds) | 97.9 | 500.0 ± 0.0 | 500.0 | 20.0 | ≥ 95% of expert | yes |
    """
    lines = [f"Command: `{results.get('command', '')}`", "",
             "| env | DQN on learned reward (true return) | normalised | QVIRL apprentice | expert | random | goal | met |",
             "|---|---|---|---|---|---|---|---|"]
    for env_name, r in results["envs"].items():
        t, a = r["true_return"], r["qvirl_apprentice_return"]
        kind, value = TRANSFER_GOALS.get(env_name, (None, None))
        goal = {"fraction": f"≥ {value:.0%} of expert", "within": f"within {value:.0%} of expert"}.get(kind, "—")
        met = transfer_goal_met(env_name, t["mean"], r["expert_return"])
        lines.append(f"| {env_name} | {t['mean']:.1f} ± {t['sem']:.1f} ({t['seeds']} seeds) | {r['normalised_score']:.1f} | "
                     f"{a['mean']:.1f} ± {a['sem']:.1f} | {r['expert_return']:.1f} | {r['random_return']:.1f} | {goal} | "
                     f"{'—' if met is None else ('yes' if met else 'no')} |")
    lines.append("")
    lines.append("Per seed (true return of the selected DQN weights / learned return used to select them / frame selected):")
    lines.append("")
    for env_name, r in results["envs"].items():
        cells = ", ".join(f"seed {x['seed']}: {x['true_return']:.1f} / {x['learned_return']:.2f} / {x['selected_at_frames']}"
                          for x in r["runs"])
        lines.append(f"- {env_name}: {cells}")
    return "\n".join(lines) + "\n"


def plot_reward_transfer(results: dict, path: str | Path) -> Path:
    """Per env: the true return of the DQN agents trained on the learned reward (per seed and mean ±
    s.e.), beside the QVIRL apprentice, the expert and the random policy; and each agent's learned
    (discounted) score over training, the only signal its weights were selected by.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.paper import plot_reward_transfer, summarise_transfer
        >>> runs = [{"seed": 0, "true_return": 490.0, "qvirl_apprentice_return": 500.0,
        ...          "score_history": [{"frames": 1000, "score": 3.0}, {"frames": 2000, "score": 9.5}]}]
        >>> results = {"envs": {"CartPole-v1": summarise_transfer(runs, expert_return=500.0, random_return=20.0)}}
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = plot_reward_transfer(results, Path(tmp) / "transfer.png")
        ...     print(path.name, path.stat().st_size > 0)
        transfer.png True
    """
    envs = list(results["envs"])
    fig = Figure(figsize=(4.5 * len(envs), 6.5))
    axes = fig.subplots(2, len(envs), squeeze=False)
    for j, name in enumerate(envs):
        r = results["envs"][name]
        ax = axes[0][j]
        labels = ["DQN on\nlearned reward", "QVIRL\napprentice"]
        means = [r["true_return"]["mean"], r["qvirl_apprentice_return"]["mean"]]
        sems = [r["true_return"]["sem"], r["qvirl_apprentice_return"]["sem"]]
        ax.bar(labels, means, yerr=sems, color=["tab:blue", "tab:orange"], alpha=0.8, capsize=4)
        ax.scatter([0] * len(r["runs"]), [x["true_return"] for x in r["runs"]], color="k", s=12, zorder=3)
        ax.axhline(r["expert_return"], color="tab:green", ls="--", label="expert")
        ax.axhline(r["random_return"], color="tab:gray", ls=":", label="random")
        ax.set_title(f"{name}: true return")
        ax.legend(loc="lower right", fontsize=8)
        ax = axes[1][j]
        for run in r["runs"]:
            hist = run.get("score_history", [])
            ax.plot([h["frames"] for h in hist], [h["score"] for h in hist], marker=".", label=f"seed {run['seed']}")
        ax.set_xlabel("frames")
        ax.set_title("learned (discounted) return of the greedy agent")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
