"""Collect results/safety_<task>*.json (one file per run/seed) into results/safety_table.md: our
J_R / J_C beside the paper's Table 3 and the risk-averse goal per task.

    python scripts/make_safety_table.py --results results results/paper_runs --out results/safety_table.md
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from torchrl_qvirl.record.atomic import atomic_write_text
from torchrl_qvirl.paper import comparison_markdown, pool_seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", nargs="+", default=["results"])
    parser.add_argument("--pattern", default="safety_Safety*.json")
    parser.add_argument("--out", default="results/safety_table.md")
    args = parser.parse_args()
    runs = defaultdict(list)
    notes = []
    paths = sorted(p for d in args.results for p in Path(d).glob(args.pattern))
    for path in paths:
        run = json.loads(path.read_text())
        runs[run["task"]].append(run["table"])
        cfg = run["config"]
        members = cfg.get("ensemble", {}).get("members", 1)
        kind = cfg.get("actor", {}).get("kind", "candidates")
        notes.append(f"- `{path}`: seed {run['seed']}, " + (f"{members} posteriors, " if members > 1 else "") +
                     ("policy apprentices, " if kind == "policy" else "") +
                     f"{cfg['train']['iterations']} iterations, "
                     f"{cfg['eval']['episodes']} test episodes, {run['wall_seconds'] / 60:.1f} min")
    if not runs:
        raise SystemExit(f"no {args.pattern} under {args.results}")
    table = comparison_markdown({task: pool_seeds(tables) for task, tables in runs.items()})
    text = "# Safety Gymnasium: ours vs the paper's Table 3\n\n" + table + "\n\nRuns:\n" + "\n".join(notes) + "\n"
    atomic_write_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
