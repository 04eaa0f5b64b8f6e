"""The package's metadata: pyproject.toml's ranges agree with constraints.txt's verified pins, and the
wheel installs and imports with the core dependencies alone."""
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"
CONSTRAINTS = ROOT / "constraints.txt"
#: Pinned in constraints.txt, installed by the Makefile with ``--no-deps``, required by no range in
#: pyproject.toml (safety-gymnasium 1.0.0 pins pygame==2.1.0, which has no Python 3.11 wheel).
NO_DEPS_PINS = {"safety-gymnasium"}
#: Importable only with an extra: module -> the extra that provides what it imports.
EXTRA_MODULES = {"torchrl_qvirl.reference.mcmc": "mcmc"}
#: What the extras bring and the core must not need.
EXTRA_IMPORTS = ("hydra", "omegaconf", "wandb", "pyro", "safety_gymnasium", "mujoco", "Box2D", "pygame",
                 "joblib", "submitit", "pytest", "hypothesis")


def _project() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["project"]


def _requirements() -> dict[str, list[Requirement]]:
    """Core (``""``) and each extra's requirements, less the extras' references to the package itself."""
    project = _project()
    groups = {"": project["dependencies"], **project["optional-dependencies"]}
    own = canonicalize_name(project["name"])
    return {group: [r for r in map(Requirement, reqs) if canonicalize_name(r.name) != own]
            for group, reqs in groups.items()}


def _pins() -> dict[str, str]:
    pins = {}
    for line in CONSTRAINTS.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        specs = list(req.specifier)
        assert len(specs) == 1 and specs[0].operator == "==", f"constraints.txt: {line!r} is not an exact pin"
        name = canonicalize_name(req.name)
        assert name not in pins, f"constraints.txt pins {req.name} twice"
        pins[name] = specs[0].version
    return pins


def test_every_dependency_has_a_pin_inside_its_range():
    pins = _pins()
    problems = []
    for group, reqs in _requirements().items():
        for req in reqs:
            name = canonicalize_name(req.name)
            where = f"[{group}] {req}" if group else str(req)
            if name not in pins:
                problems.append(f"{where}: no pin in constraints.txt")
            elif not req.specifier.contains(pins[name], prereleases=True):
                problems.append(f"{where}: the pin {pins[name]} is outside the range")
    assert not problems, "\n".join(problems)


def test_every_pin_belongs_to_a_dependency():
    required = {canonicalize_name(r.name) for reqs in _requirements().values() for r in reqs}
    stray = set(_pins()) - required - NO_DEPS_PINS
    assert not stray, f"pins in constraints.txt that no pyproject.toml range asks for: {sorted(stray)}"
    assert NO_DEPS_PINS <= set(_pins())


def test_all_extra_covers_the_runtime_extras():
    project = _project()
    extras = set(project["optional-dependencies"])
    (all_req,) = map(Requirement, project["optional-dependencies"]["all"])
    assert all_req.extras == extras - {"all", "test", "docs"}


def test_makefile_installs_from_the_constraints():
    makefile = (ROOT / "Makefile").read_text()
    assert "-c $(CONSTRAINTS)" in makefile and "CONSTRAINTS := constraints.txt" in makefile
    assert "$(call pin,torch)" in makefile  # torch first, at its pin: an open range pulls a CUDA build
    for name in NO_DEPS_PINS:
        assert f'--no-deps "$(call pin,{name})"' in makefile
    assert "$(STAMP): pyproject.toml $(CONSTRAINTS)" in makefile


@pytest.mark.slow  # builds the wheel and a fresh venv (~2 min: torch from the local wheel, the core from the index)
def test_wheel_installs_and_imports_with_the_core_only(tmp_path):
    src = tmp_path / "src"  # build from a copy: setuptools leaves build/ and *.egg-info beside the sources
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "torchrl_qvirl", src / "torchrl_qvirl",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(*cmd, cwd=tmp_path):
        proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        return proc.stdout

    wheels = tmp_path / "wheels"
    run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", wheels, src)
    (wheel,) = wheels.glob("torchrl_qvirl-*.whl")
    run(sys.executable, "-m", "venv", tmp_path / "venv")
    py = tmp_path / "venv" / "bin" / "python"
    run(py, "-m", "pip", "install", "-q", f"torch=={_pins()['torch']}")  # first: no CUDA build
    run(py, "-m", "pip", "install", "-q", "-c", CONSTRAINTS, wheel)
    run(py, "-m", "pip", "check")

    probe = (  # every module of the installed wheel but those of EXTRA_MODULES
        "import importlib, importlib.util, pkgutil, torchrl_qvirl\n"
        "def fail(name): raise ImportError(name)\n"
        "names = [m.name for m in pkgutil.walk_packages(torchrl_qvirl.__path__, 'torchrl_qvirl.', onerror=fail)]\n"
        "for name in names:\n"
        f"    if name not in {sorted(EXTRA_MODULES)!r}:\n"
        "        importlib.import_module(name)\n"
        "print(torchrl_qvirl.__file__)\n"
        f"print([m for m in {EXTRA_IMPORTS!r} if importlib.util.find_spec(m) is not None])\n"
        "print(len(names))\n"
    )
    out = run(py, "-c", probe).splitlines()[-3:]  # cwd tmp_path: not the checkout's torchrl_qvirl
    assert Path(out[0]).is_relative_to(tmp_path / "venv"), out[0]
    assert out[1] == "[]", f"the core install brings extras' packages: {out[1]}"
    assert int(out[2]) > 50  # the wheel holds the subpackages' modules
