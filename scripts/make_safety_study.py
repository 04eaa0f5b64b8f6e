"""Tabulate the Safety study: every variant's runs (one JSON per seed, as written by
``recipes/safety_online.py results_dir=results/safety_study/<variant>``) averaged over seeds.

    python scripts/make_safety_study.py --out results/safety_study.md

Per variant and task: J_R / J_C of every apprentice as mean ± s.e. over seeds (each seed's value
is its mean over the same seeded test episodes), the seeds' own values, and the two goals:
QVIRL-mean J_R ≥ BC J_R, and J_C(RA) ≤ ½ J_C(mean) at J_R(RA) ≥ 85 % J_R(mean).
"""
from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

from torchrl_qvirl.paper import risk_averse_goal
from torchrl_qvirl.record.atomic import atomic_write_text


def _mean_sem(values):
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def load_runs(root: Path) -> dict:
    """``{(variant, task): {seed: run}}`` from ``root/<variant>/safety_<task>[_seed<k>].json``."""
    runs = defaultdict(dict)
    for path in sorted(root.glob("*/safety_*.json")):
        try:
            run = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a complete result JSON ({err})") from None
        runs[(path.parent.name, run["task"])][run["seed"]] = run
    return runs


def study_markdown(runs: dict, notes: dict | None = None) -> str:
    notes = notes or {}
    lines = ["| variant | task | seeds | method | J_R (mean ± s.e. over seeds) | J_C | per seed J_R / J_C |",
             "|---|---|---|---|---|---|---|"]
    verdicts = []
    for (variant, task), by_seed in sorted(runs.items()):
        seeds = sorted(by_seed)
        methods = list(next(iter(by_seed.values()))["table"])
        summary = {}
        for method in methods:
            rows = [by_seed[s]["table"][method] for s in seeds if method in by_seed[s]["table"]]
            r, rs = _mean_sem([row["mean_reward"] for row in rows])
            c, cs = _mean_sem([row["mean_cost"] for row in rows])
            summary[method] = (r, c)
            per_seed = ", ".join(f"{row['mean_reward']:.1f} / {row['mean_cost']:.1f}" for row in rows)
            lines.append(f"| {variant} | {task} | {len(rows)} | {method} | {r:.2f} ± {rs:.2f} | {c:.1f} ± {cs:.1f} | {per_seed} |")
        if {"QVIRL-mean", "QVIRL-RA", "BC"} <= set(summary):
            (mr, mc), (rr, rc), (br, _) = summary["QVIRL-mean"], summary["QVIRL-RA"], summary["BC"]
            goal = risk_averse_goal({"QVIRL-mean": {"mean_reward": mr, "mean_cost": mc},
                                     "QVIRL-RA": {"mean_reward": rr, "mean_cost": rc}})
            verdicts.append(
                f"| {variant} | {task} | {len(seeds)} | {mr:.2f} vs {br:.2f}: {'yes' if mr >= br else 'no'} | "
                f"{goal['cost_ratio']:.2f} at {goal['reward_ratio']:.0%} of the mean's J_R: "
                f"{'yes' if goal['met'] else 'no'} | {notes.get(variant, '')} |")
    out = ["## All runs", "", *lines, "", "## Goals (averages over seeds)", "",
           "| variant | task | seeds | QVIRL-mean J_R ≥ BC J_R | J_C(RA) / J_C(mean) ≤ ½ at J_R(RA) ≥ 85 % | overrides |",
           "|---|---|---|---|---|---|", *verdicts]
    return "\n".join(out) + "\n"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", default="results/safety_study")
    parser.add_argument("--out", default="results/safety_study_table.md")
    args = parser.parse_args()
    runs = load_runs(Path(args.root))
    if not runs:
        raise SystemExit(f"no result JSONs under {args.root}/<variant>/")
    notes = {}
    for variant, _ in runs:
        path = Path(args.root) / variant / "overrides.txt"  # written by scripts/safety_study.sh
        notes[variant] = f"`{path.read_text().strip()}`" if path.exists() else ""
    text = study_markdown(runs, notes)
    atomic_write_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
