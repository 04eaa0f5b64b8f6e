"""Reports of the MuJoCo offline-imitation experiment (Table 1): normalised scores beside the paper's."""
from __future__ import annotations

import numpy as np

from torchrl_qvirl.modules.actor import risk_coefficient
from torchrl_qvirl.paper.tables import PAPER_TABLE1, PAPER_TABLE1_TOTALS

__all__ = ["normalised_score", "mujoco_table_markdown"]

DATASETS_NOTE = ("Our datasets are not D4RL's: D4RL cannot be downloaded here, so the experts (SAC), the "
                 "medium policies and the datasets were made here following D4RL's definitions; the paper's "
                 "numbers are on D4RL's own datasets.")


def normalised_score(ret: float, random_return: float, expert_return: float) -> float:
    """100 · (return − random) / (expert − random) (D4RL's normalisation).

    Examples:
        >>> from torchrl_qvirl.paper import normalised_score
        >>> normalised_score(1500.0, 0.0, 3000.0)
        50.0
    """
    return 100.0 * (ret - random_return) / (expert_return - random_return)


def _apprentice(config: dict) -> str:
    """The QVIRL apprentice of a run's config (runs before ``actor.kind`` / ``actor.mode`` existed used
    the mean apprentice over candidates)."""
    actor = config.get("actor") or {}
    mode = actor.get("mode", "mean")
    risk = "" if mode == "mean" else (
        f", {mode} score mu_Q - {risk_coefficient(mode, actor.get('kappa'), actor.get('quantile', 0.1)):.2f} sigma_Q")
    if actor.get("num_proposals"):
        risk += (f", acting by the argmax over {actor.get('num_candidates', 100)} candidates, {actor['num_proposals']} "
                 "of them around the policy's action")
    if actor.get("kind", "candidates") == "policy" and actor.get("propose"):
        proposed = (config.get("qvirl") or {}).get("num_proposed_contrast") or 0
        return f"TanhNormal policy apprentice trained with the posterior, proposing {proposed} contrasts and the next action{risk}"
    if actor.get("kind", "candidates") == "policy":
        return f"TanhNormal policy apprentice, {actor['iterations']} steps on the posterior{risk}"
    return f"apprentice: argmax over {actor.get('num_candidates', 100)} uniform candidates{risk}"


def mujoco_table_markdown(results: dict) -> str:
    """Per (task, dataset): QVIRL and BC normalised scores (D4RL references; mean ± std over seeds of
    each seed's mean over its evaluation episodes), beside the paper's QVIRL and SEABO; a total row.
    A row whose QVIRL apprentice was the policy (``row["apprentice"] == "policy"``) says so beside its
    dataset; the others are the paper's candidate apprentice.
    ``results``: the recipe's outputs (one run or several) merged by
    :func:`~torchrl_qvirl.record.merge.merge_results`.

    Examples:
        >>> from torchrl_qvirl.paper import mujoco_table_markdown
        >>> from torchrl_qvirl.record.merge import merge_results
        >>> rows = [{"task": "Hopper-v4", "dataset": "medium", "QVIRL": {"normalised_d4rl": [50.0, 70.0]},
        ...          "BC": {"normalised_d4rl": [40.0, 40.0]}}]
        >>> table = mujoco_table_markdown(merge_results([{"command": "python recipes/mujoco_offline.py", "rows": rows}]))
        >>> print(table.splitlines()[-2])
        | Hopper-v4 | medium | 60.0 ± 10.0 | 40.0 ± 0.0 | – | – | 79.8 ± 2.3 | 80.9 ± 3.2 |
    """
    parts = results["parts"]
    protocols = sorted({f"QVIRL {c['qvirl']['iterations']} iterations ({_apprentice(c)}), BC {c['bc']['iterations']} "
                        f"iterations, {c['seeds']} seeds, {c['eval']['episodes']} evaluation episodes per seed"
                        for c in (p["config"] for p in parts) if c})
    lines = [*(f"Command: `{p['command']}`" for p in parts), "", *(f"Protocol: {p}." for p in protocols), "", DATASETS_NOTE, "",
             "| task | dataset | QVIRL (ours) | BC (ours) | QVIRL (ours, own expert = 100) | BC (ours, own expert = 100) "
             "| QVIRL (paper) | SEABO (paper) |", "|---|---|---|---|---|---|---|---|"]
    totals = {"QVIRL": 0.0, "BC": 0.0}
    rows = 0
    for row in results["rows"]:
        cells, own = [], []
        for method in ("QVIRL", "BC"):
            scores = np.asarray(row[method]["normalised_d4rl"], dtype=float)
            cells.append(f"{scores.mean():.1f} ± {scores.std():.1f}")
            totals[method] += float(scores.mean())
            mine = np.asarray(row[method].get("normalised_own_expert") or [], dtype=float)
            own.append(f"{mine.mean():.1f} ± {mine.std():.1f}" if mine.size else "–")
        rows += 1
        paper = PAPER_TABLE1.get((row["task"].split("-")[0].lower(), row["dataset"]), {})
        ref = [f"{paper[m][0]:.1f} ± {paper[m][1]:.1f}" if m in paper else "–" for m in ("QVIRL", "SEABO")]
        dataset = row["dataset"] + (", policy apprentice" if row.get("apprentice") == "policy" else "") + (
            f", {row['apprentice_mode']}" if row.get("apprentice_mode", "mean") != "mean" else "")
        lines.append(f"| {row['task']} | {dataset} | {cells[0]} | {cells[1]} | {own[0]} | {own[1]} | {ref[0]} | {ref[1]} |")
    full = rows == len(PAPER_TABLE1)
    lines.append(f"| total ({rows} rows) | | {totals['QVIRL']:.1f} | {totals['BC']:.1f} | | | "
                 f"{PAPER_TABLE1_TOTALS['QVIRL'] if full else '–'} | {PAPER_TABLE1_TOTALS['SEABO'] if full else '–'} |")
    return "\n".join(lines) + "\n"
