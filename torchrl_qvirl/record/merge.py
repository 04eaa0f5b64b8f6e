"""One results table from many jobs: merge the per-job result files of a sweep (e.g. a hydra
``-m`` multirun, one JSON per job) into one results dict."""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path

__all__ = ["merge_results"]


def merge_results(parts: Iterable[str | Path | Mapping]) -> dict:
    """Merge result files (paths, or already-loaded dicts) of one recipe into one results dict.

    ``records``, ``runs`` and ``rows`` (the MuJoCo recipe's, ``recipes/mujoco_offline.py``) are
    concatenated in the order given, ``references`` and ``paper_targets`` are united (the parts of one
    recipe agree on them), and ``parts`` lists each part's ``file`` (``None`` for a dict), ``command``,
    ``config`` and ``provenance``. The classic-control output (``recipes/classic_control.py``) merges into the shape
    :func:`~torchrl_qvirl.paper.classic_control_markdown` and :func:`~torchrl_qvirl.paper.plot_classic_control` take, as
    ``scripts/replot_classic_control.py`` does for its inputs; the MuJoCo output into the shape
    :func:`~torchrl_qvirl.paper.mujoco.mujoco_table_markdown` takes.

    Examples:
        >>> from torchrl_qvirl.record import merge_results
        >>> a = {"command": "python recipes/classic_control.py num_trajectories=[1]", "records": [{"n_traj": 1}],
        ...      "references": {"CartPole-v1": {"expert_return": 500.0}}}
        >>> b = {"command": "python recipes/classic_control.py num_trajectories=[3]", "records": [{"n_traj": 3}]}
        >>> merged = merge_results([a, b])              # paths of result files work too
        >>> merged["records"], list(merged["references"])
        ([{'n_traj': 1}, {'n_traj': 3}], ['CartPole-v1'])
        >>> [part["command"].split()[-1] for part in merged["parts"]]
        ['num_trajectories=[1]', 'num_trajectories=[3]']
    """
    merged: dict = {"parts": [], "records": [], "runs": [], "rows": [], "references": {}, "paper_targets": {}}
    for part in parts:
        file = None
        if not isinstance(part, Mapping):
            file, part = str(part), json.loads(Path(part).read_text())
        if "records" not in part and "rows" not in part:
            raise KeyError(f"not a results file (no 'records' or 'rows'): {file or sorted(part)}")
        merged["parts"].append({"file": file, "command": part.get("command"), "config": part.get("config"),
                                "provenance": part.get("provenance")})
        for key in ("records", "runs", "rows"):
            merged[key] += part.get(key, [])
        merged["references"].update(part.get("references", {}))
        merged["paper_targets"].update(part.get("paper_targets", {}))
    if not merged["parts"]:
        raise ValueError("merge_results needs at least one part")
    return merged
