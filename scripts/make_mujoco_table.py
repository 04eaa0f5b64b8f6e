"""Merge per-job results of recipes/mujoco_offline.py (e.g. one job per dataset) into results/mujoco_table.md.

    python scripts/make_mujoco_table.py results/mujoco_offline/*.json --out results/mujoco_table.md
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_qvirl.record import merge_results
from torchrl_qvirl.record.atomic import atomic_write_text
from torchrl_qvirl.paper.mujoco import mujoco_table_markdown


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="result JSONs of recipes/mujoco_offline.py, in table order")
    parser.add_argument("--out", default="results/mujoco_table.md")
    args = parser.parse_args()
    table = mujoco_table_markdown(merge_results(args.results))
    atomic_write_text(Path(args.out), table)
    print(table)


if __name__ == "__main__":
    main()
