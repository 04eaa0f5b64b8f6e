"""Every recipe writes to git-ignored places by default (``outputs/``, ``models/``, ``logs/``): running one, as
``make demo`` does, leaves ``git status`` clean; committing a result is a deliberate ``results_dir=``/``results_path=``
(or a ``make reproduce-*`` target)."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "recipes" / "config").glob("*.yaml"))
#: Config keys a recipe writes to (the inputs — demonstrations, datasets, experts, references — are not outputs).
OUTPUT_KEYS = ("results_dir", "results_path", "plot_path", "table_path", "models_dir", "output.checkpoint",
               "output.results", "logger.log_dir", "labels_dir")


def _outputs(path: Path) -> dict[str, str]:
    cfg = OmegaConf.load(path)
    out = {}
    for key in OUTPUT_KEYS:
        value = OmegaConf.select(cfg, key, throw_on_resolution_failure=False)
        if isinstance(value, str):
            out[key] = value
    return out


def _ignored(relative: str) -> bool:
    return subprocess.run(["git", "check-ignore", "-q", "--no-index", relative], cwd=ROOT).returncode == 0


def test_the_configs_name_outputs():
    assert len(CONFIGS) >= 8
    assert sum(len(_outputs(p)) for p in CONFIGS) >= 15  # the check below sees the recipes' output keys


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_default_outputs_are_git_ignored(config):
    tracked = {key: value for key, value in _outputs(config).items() if not _ignored(value.rstrip("/") + "/x")
               and not _ignored(value)}
    assert tracked == {}, f"{config.name} writes into tracked folders by default: {tracked}"


def test_the_check_sees_a_tracked_folder():
    assert not _ignored("results/x.json") and _ignored("outputs/x.json")
