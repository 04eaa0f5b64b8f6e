"""Tables of recipes/mujoco_iql.py's results: the labellings' reward recovery (Spearman's ρ against the true
reward, per transition and per trajectory return) and the IQL members' normalised scores, per (task, dataset).

    python scripts/make_mujoco_iql_table.py outputs/mujoco_iql/*.json --out outputs/mujoco_iql_table.md
    python scripts/make_mujoco_iql_table.py results/mujoco_iql/*.json --into results/mujoco_iql.md

Inputs: the recipe's result JSONs (runs with ``iql.train=false`` give the recovery columns and BC) and their
``.progress.jsonl`` files beside them (a run still training: its last evaluation, marked with its step).
Every figure is the mean ± standard deviation over the seeds found (their number beside it). Beside the two
tables: each finished member's learning curve (its evaluations every ``eval.every`` steps) and the mean of its last
five evaluations. ``--into`` rewrites only the part of a hand-written page between the two marker lines
``<!-- tables:begin -->`` and ``<!-- tables:end -->``, so the page's set-up and reading stay as written.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_qvirl.record.atomic import atomic_write_text
from torchrl_qvirl.paper.tables import PAPER_TABLE1

BEGIN, END = "<!-- tables:begin -->", "<!-- tables:end -->"
LAST_EVALUATIONS = 5
LABELS = ("qvirl_mean", "qvirl_lcb", "seabo", "true_reward", "constant")
NAMES = {"qvirl_mean": "QVIRL μ_R", "qvirl_lcb": "QVIRL LCB", "seabo": "SEABO (ours)", "true_reward": "true reward",
         "constant": "constant"}


def _cell(values) -> str:
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return "–"
    return f"{np.mean(values):.2f} ± {np.std(values):.2f} ({len(values)})" if len(values) > 1 else f"{values[0]:.2f} (1)"


def _steps(n: int) -> str:
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def _score(values) -> str:
    if not values:
        return "–"
    return f"{np.mean(values):.1f} ± {np.std(values):.1f} ({len(values)})" if len(values) > 1 else f"{values[0]:.1f} (1)"


def collect(paths):
    """Per row: recovery figures, BC scores and IQL scores (final, or the last evaluation of a run in progress)."""
    rows = defaultdict(lambda: {"recovery": defaultdict(dict), "bc": {}, "iql": defaultdict(dict), "curves": {},
                                "commands": set()})
    for path in map(Path, paths):
        out = json.loads(path.read_text())
        row = rows[(out["task"], out["dataset"])]
        row["commands"].add(out["command"])
        for key, label in out["labels"].items():
            row["recovery"][key] = label["recovery"]
        for seed, bc in out["bc"].items():
            row["bc"][seed] = bc["normalised"]
        iterations = out["config"]["iql"]["iterations"]
        for key, member in out.get("iql", {}).items():
            row["iql"][key] = {"normalised": member["normalised"], "step": iterations, "of": iterations}
            row["curves"][key] = [(int(step), float(score)) for step, score in member.get("curve", [])]
        progress = path.with_suffix(".progress.jsonl")
        if progress.exists() and not out.get("iql"):
            last = {}
            for line in progress.read_text().splitlines():
                entry = json.loads(line)
                last[entry["iteration"]] = entry
            if last:
                entry = last[max(last)]
                for key, value in entry.items():
                    if "/seed" in key:
                        row["iql"][key] = {"normalised": value, "step": entry["iteration"], "of": entry["iterations"]}
    return rows


def _member_name(key: str) -> str:
    label, seed = key.split("/")
    return f"{NAMES.get(label, label)}, {seed.replace('seed', 'seed ')}"


def _curves(task: str, dataset: str, curves: dict) -> list[str]:
    """The learning curves of one row's finished members (one column each) and the mean of their last evaluations."""
    order = {label: i for i, label in enumerate(LABELS)}
    keys = sorted((k for k, c in curves.items() if c), key=lambda k: (order.get(k.split("/")[0], len(order)), k))
    if not keys:
        return []
    steps = sorted({step for k in keys for step, _ in curves[k]})
    lines = ["", f"## {task} {dataset}: the learning curves (normalised score of the same test episodes)", "",
             "| IQL steps | " + " | ".join(_member_name(k) for k in keys) + " |", "|---|" + "---|" * len(keys)]
    for step in steps:
        cells = [dict(curves[k]).get(step) for k in keys]
        lines.append(f"| {_steps(step)} | " + " | ".join("–" if c is None else f"{c:.1f}" for c in cells) + " |")
    tails = []
    for k in keys:
        last = [score for _, score in curves[k][-LAST_EVALUATIONS:]]
        first_step = curves[k][-len(last)][0]
        tails.append(f"{_member_name(k)} {np.mean(last):.1f} ({_steps(first_step)}–{_steps(curves[k][-1][0])})")
    lines += ["", f"Mean of the last {LAST_EVALUATIONS} evaluations: " + "; ".join(tails) + "."]
    return lines


def replace_between_markers(page: str, tables: str, name: str = "the page") -> str:
    """``page`` with the text between its marker lines replaced by ``tables``; a clear error when a marker is missing."""
    begin, end = page.find(BEGIN), page.find(END)
    if begin < 0 or end < 0 or end < begin:
        raise SystemExit(f"{name} lacks the marker lines {BEGIN!r} and {END!r} (in that order) around its tables; "
                         f"add them where the tables go, or write a new file with --out")
    return page[: begin + len(BEGIN)] + "\n\n" + tables.rstrip("\n") + "\n\n" + page[end:]


def markdown(rows) -> str:
    lines = ["## Reward recovery: Spearman's ρ with the true reward (per transition / per trajectory return)", "",
             "| task | dataset | " + " | ".join(NAMES[k] for k in LABELS if k not in ("true_reward", "constant")) + " |",
             "|---|---|" + "---|" * 3]
    for (task, dataset), row in sorted(rows.items()):
        cells = []
        for label in ("qvirl_mean", "qvirl_lcb", "seabo"):
            found = [v for k, v in row["recovery"].items() if k.split("/")[0] == label]
            cells.append(f"{_cell([f['transition_spearman'] for f in found])} / {_cell([f['return_spearman'] for f in found])}")
        lines.append(f"| {task} | {dataset} | " + " | ".join(cells) + " |")
    lines += ["", "## IQL on each labelling: D4RL-normalised score (mean ± std over seeds, their number)", "",
              "| task | dataset | " + " | ".join(NAMES[k] + " + IQL" for k in LABELS) + " | BC | QVIRL (paper) | SEABO (paper) |",
              "|---|---|" + "---|" * (len(LABELS) + 3)]
    for (task, dataset), row in sorted(rows.items()):
        cells = []
        for label in LABELS:
            found = [v for k, v in row["iql"].items() if k.split("/")[0] == label]
            steps = sorted({(f["step"], f["of"]) for f in found})
            note = "" if not steps or all(s == o for s, o in steps) else f" at {', '.join(_steps(s) for s, _ in steps)} of {_steps(steps[0][1])} steps"
            cells.append(_score([f["normalised"] for f in found]) + note)
        paper = PAPER_TABLE1.get((task.split("-")[0].lower(), dataset), {})
        ref = [f"{paper[m][0]:.1f}" if m in paper else "–" for m in ("QVIRL", "SEABO")]
        lines.append(f"| {task} | {dataset} | " + " | ".join(cells) + f" | {_score(list(row['bc'].values()))} | {ref[0]} | {ref[1]} |")
    for (task, dataset), row in sorted(rows.items()):
        lines += _curves(task, dataset, row["curves"])
    lines += ["", "Commands:", ""] + [f"- `{c}`" for row in rows.values() for c in sorted(row["commands"])]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="result JSONs of recipes/mujoco_iql.py")
    parser.add_argument("--out", default=None, help="write the markdown here (default: print only)")
    parser.add_argument("--into", default=None, help="rewrite the tables between the marker lines of this page")
    args = parser.parse_args()
    table = markdown(collect(args.results))
    if args.out:
        atomic_write_text(Path(args.out), table)
    if args.into:
        page = Path(args.into)
        if not page.exists():
            raise SystemExit(f"--into {page}: no such page (write a new file with --out)")
        atomic_write_text(page, replace_between_markers(page.read_text(), table, name=str(page)))
    print(table)


if __name__ == "__main__":
    main()
