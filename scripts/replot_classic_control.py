"""Merge classic-control result files, re-draw Fig. 2 with the expert/random reference returns and
write the table of mean returns beside the paper's targets.

    python scripts/replot_classic_control.py results/classic_control_cartpole_acrobot.json results/classic_control_lunarlander.json \
        --out results/classic_control.png --json results/classic_control.json --table results/classic_control.md
"""
import argparse

from torchrl_qvirl.record import merge_results
from torchrl_qvirl.record.atomic import atomic_write_json, atomic_write_text
from torchrl_qvirl.paper import classic_control_markdown, classic_control_references, plot_classic_control
from torchrl_qvirl.paper.tables import PAPER_TARGETS

parser = argparse.ArgumentParser()
parser.add_argument("results", nargs="+")
parser.add_argument("--out", required=True, help="PNG path")
parser.add_argument("--json", help="write the merged results here (mean return per model, no per-episode returns)")
parser.add_argument("--table", help="write the markdown table here")
args = parser.parse_args()
merged = merge_results(args.results)  # the parts' records and runs, in the order given
merged.pop("rows")  # the MuJoCo recipe's key, empty here
# the reference returns as measured today (the parts may carry older copies) and the paper's targets
merged["references"] = {env: classic_control_references(env) for env in merged["references"]}
merged["paper_targets"] = PAPER_TARGETS
plot_classic_control(merged, args.out)
print(f"wrote {args.out} ({len(merged['records'])} trained models)")
table = classic_control_markdown(merged)
print(table)
if args.json:  # one row per trained model; the per-episode returns stay in the part files
    slim = [{k: v for k, v in r.items() if k != "returns"} | {"episodes": len(r["returns"])} for r in merged["records"]]
    atomic_write_json(args.json, merged | {"records": slim}, indent=0)
if args.table:
    atomic_write_text(args.table, table)
