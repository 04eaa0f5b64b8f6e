"""Re-draw a classic-control results figure with the current expert/random reference returns.

    python scripts/replot_classic_control.py results/classic_control_cartpole_acrobot.json [more.json ...] --out results/classic_control.png
"""
import argparse
import json

from torchrl_qvirl.envs import check_classic_env_name
from torchrl_qvirl.record import plot_classic_control

parser = argparse.ArgumentParser()
parser.add_argument("results", nargs="+")
parser.add_argument("--out", required=True)
args = parser.parse_args()
merged = {"records": [], "references": {}}
for path in args.results:
    data = json.loads(open(path).read())
    merged["records"] += data["records"]
    for env in data["references"]:
        merged["references"][env] = check_classic_env_name(env).to_dict()
plot_classic_control(merged, args.out)
print(f"wrote {args.out} ({len(merged['records'])} trained models)")
