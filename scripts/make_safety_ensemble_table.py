"""The ensemble decision table: independent ensembles of K posteriors (``scripts/safety_ensemble.py`` outputs, one
group of seeds each) against the single runs they are made of and against BC, per ensemble and as mean ± s.e.
over the ensembles (each ensemble's value is its mean over the same 20 test episodes). An ensemble is a
``scripts/safety_ensemble.py`` output or a ``recipes/safety_online.py ensemble.members=K`` results file.

    python scripts/make_safety_ensemble_table.py --task SafetyPointGoal1-v0 \\
        --ensembles results/safety_study/point_ensemble/*.json \\
        --runs results/safety_study/amd_default results/safety_study/point_ensemble_members \\
        --out results/safety_study/point_ensemble/decision.md

Rows: the mixture's mean and RA apprentices, the mean of the members' BC actions (BC-ensemble), and the
members' own single-run QVIRL-mean, QVIRL-RA and BC averaged over the group; then the two goals
(QVIRL-mean J_R ≥ BC J_R, and J_C(RA) ≤ ½ J_C(mean) at J_R(RA) ≥ 85 % J_R(mean)).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_qvirl.paper import pool_seeds, risk_averse_goal
from torchrl_qvirl.record.atomic import atomic_write_text

ENSEMBLE_ROWS = {"ensemble-mean": "ensemble mean (κ = 0)", "ensemble-RA": "ensemble RA (0.1-quantile)",
                 "BC-ensemble": "BC-ensemble (mean action)"}
SINGLE_ROWS = {"QVIRL-mean": "single QVIRL-mean (group mean)", "QVIRL-RA": "single QVIRL-RA (group mean)",
               "BC": "single BC (group mean)"}


RECIPE_ROWS = {"QVIRL-mean": "ensemble-mean", "QVIRL-RA": "ensemble-RA", "BC-ensemble": "BC-ensemble"}


def groups(paths, task) -> dict:
    """``{seeds: {apprentice: row}}``, the tables of every ``safety_ensemble.py`` output of ``task`` merged per seed
    group; a ``recipes/safety_online.py ensemble.members=K`` results file counts as the ensemble of its members' seeds
    (its QVIRL-mean / QVIRL-RA rows are the mixture's)."""
    out = {}
    for path in paths:
        data = json.loads(Path(path).read_text())
        if data["task"] != task:
            continue
        if "members" in data:  # the recipe's own ensemble run
            seeds, table = [m["seed"] for m in data["members"]], {RECIPE_ROWS[k]: v for k, v in data["table"].items() if k in RECIPE_ROWS}
        else:
            seeds, table = data["seeds"], data["table"]
        out.setdefault(tuple(seeds), {}).update(table)
    if not out:
        raise ValueError(f"no ensemble of {task} among {list(map(str, paths))}")
    return out


def single_runs(dirs, task) -> dict:
    """``{seed: table}`` of the single runs (``safety_<task>[_seed<k>].json``) under ``dirs``."""
    runs = {}
    for d in dirs:
        for path in sorted(Path(d).glob(f"safety_{task}*.json")):
            run = json.loads(path.read_text())
            if run["task"] == task and "members" not in run:
                runs[run["seed"]] = run["table"]
    return runs


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--ensembles", nargs="+", required=True)
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    ens, runs = groups(args.ensembles, args.task), single_runs(args.runs, args.task)
    tables = {}  # seeds -> {label: {mean_reward, mean_cost}}, one table per ensemble as pool_seeds reads them
    for seeds, table in sorted(ens.items()):
        missing = [s for s in seeds if s not in runs]
        if missing:
            raise ValueError(f"no single run of seeds {missing} under {args.runs}")
        rows = {label: {m: table[key][m] for m in ("mean_reward", "mean_cost")}
                for key, label in ENSEMBLE_ROWS.items() if key in table}
        rows |= {label: {m: sum(runs[s][key][m] for s in seeds) / len(seeds) for m in ("mean_reward", "mean_cost")}
                 for key, label in SINGLE_ROWS.items()}
        tables[seeds] = rows
    order = list(tables)
    pooled = pool_seeds(list(tables.values()))  # mean and s.e. over the ensembles
    head = "| apprentice | " + " | ".join(f"seeds {','.join(map(str, s))} J_R / J_C" for s in order)
    lines = [f"# Posterior-ensemble decision on {args.task}: {len(order)} ensembles of {len(order[0])} posteriors", "",
             head + " | mean ± s.e. over ensembles J_R | J_C |", "|---" * (len(order) + 3) + "|"]
    summary = {}
    for label, p in pooled.items():
        cells = [f"{tables[s][label]['mean_reward']:.2f} / {tables[s][label]['mean_cost']:.1f}" if label in tables[s]
                 else "–" for s in order]
        rs, cs = p.get("sem_reward", float("nan")), p.get("sem_cost", float("nan"))
        summary[label] = (p["mean_reward"], p["mean_cost"], p["num_seeds"])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {p['mean_reward']:.2f} ± {rs:.2f} | {p['mean_cost']:.1f} ± {cs:.1f} |")
    mean, ra = summary[ENSEMBLE_ROWS["ensemble-mean"]], summary[ENSEMBLE_ROWS["ensemble-RA"]]
    bc = summary[SINGLE_ROWS["BC"]]
    lines += ["", f"- goal 1 with the ensemble (its mean apprentice's J_R ≥ single BC's): {mean[0]:.2f} vs {bc[0]:.2f}, "
              f"{'met' if mean[0] >= bc[0] else 'not met'} (over {mean[2]} ensembles)"]
    if ENSEMBLE_ROWS["BC-ensemble"] in summary:
        bce = summary[ENSEMBLE_ROWS["BC-ensemble"]]
        lines.append(f"- against the BC-ensemble of the same seeds: {mean[0]:.2f} vs {bce[0]:.2f} (over {bce[2]} ensembles)")
    goal = risk_averse_goal({"QVIRL-mean": {"mean_reward": mean[0], "mean_cost": mean[1]},
                             "QVIRL-RA": {"mean_reward": ra[0], "mean_cost": ra[1]}})
    lines.append(f"- RA goal (J_C(RA) ≤ ½ J_C(mean) at J_R(RA) ≥ 85 % J_R(mean)) on the ensembles: cost ratio "
                 f"{goal['cost_ratio']:.2f}, reward ratio {goal['reward_ratio']:.2f}, {'met' if goal['met'] else 'not met'}")
    text = "\n".join(lines) + "\n"
    if args.out:
        atomic_write_text(args.out, text)
    print(text)
    return text


if __name__ == "__main__":
    main()
