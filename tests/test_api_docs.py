"""The API documentation is complete and its names are real: every exported class and function has an
``Examples:`` block that the doctest run collects, the API reference under ``docs/api/`` documents every
export, every dotted ``torchrl_qvirl.x.y`` name of README.md and docs/ imports, and ``make docs`` builds with
warnings as errors in CI."""
from __future__ import annotations

import doctest
import importlib
import importlib.util
import inspect
import re
from pathlib import Path

import pytest

from api_exports import defining_modules, documented_objects, exports, resolves
from test_doctests import MODULES as DOCTESTED_MODULES

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: An autodoc directive of the API pages and the name it documents.
AUTODOC = re.compile(r"^\.\. auto(?:class|function|exception|data|module)::\s+(\S+)", re.M)
CURRENT_MODULE = re.compile(r"^\.\. (?:current)?module::\s+(\S+)", re.M)
#: A dotted name of the package in prose, code or a role (``torchrl_qvirl.envs.QVIRLReward``).
DOTTED = re.compile(r"\btorchrl_qvirl(?:\.[A-Za-z_]\w*)+")


def test_exports_are_listed():
    names = exports()
    assert "torchrl_qvirl.QVIRLLoss" in names and "torchrl_qvirl.functional.meanfield_log_prob" in names
    assert len(documented_objects()) >= 100, len(documented_objects())


def test_every_export_has_an_example():
    missing = [name for name, obj in documented_objects().items()
               if "Examples:" not in (obj.__doc__ or "") or ">>>" not in (obj.__doc__ or "")]
    assert not missing, f"{len(missing)} exported names without an Examples block:\n" + "\n".join(missing)


def test_every_example_is_doctested():
    """Each export's Examples block is found by the doctest run of ``tests/test_doctests.py``."""
    assert set(defining_modules()) <= set(DOCTESTED_MODULES)
    found: dict[str, set[str]] = {}
    missed = []
    for name, obj in documented_objects().items():
        module = obj.__module__
        if module not in found:
            tests = doctest.DocTestFinder().find(importlib.import_module(module))
            found[module] = {t.name for t in tests if t.examples}
        if f"{module}.{obj.__qualname__}" not in found[module]:
            missed.append(name)
    assert not missed, f"Examples not collected by the doctest run: {missed}"


def _documented() -> tuple[set[int], set[str], str]:
    """The ids of the objects the API pages document, the modules they document, and the pages' text."""
    ids, modules, text = set(), set(), ""
    for page in sorted((DOCS / "api").glob("*.rst")):
        source = page.read_text()
        text += source
        current = None
        for line in source.splitlines():
            if match := CURRENT_MODULE.match(line):
                current = match.group(1)
                continue
            if match := AUTODOC.match(line):
                target = match.group(1)
                if line.startswith(".. automodule::"):
                    modules.add(target)
                    continue
                full = target if target.startswith("torchrl_qvirl.") else f"{current}.{target}"
                module_name, _, attr = full.rpartition(".")
                ids.add(id(getattr(importlib.import_module(module_name), attr)))
    return ids, modules, text


def test_api_reference_documents_every_export():
    ids, modules, text = _documented()
    missing = []
    for name, obj in exports().items():
        if inspect.ismodule(obj):
            if obj.__name__ not in modules:
                missing.append(name)
        elif id(obj) not in ids:
            missing.append(name)
    assert not missing, f"exported but not in docs/api/: {missing}"
    top = (DOCS / "api" / "torchrl_qvirl.rst").read_text()
    import torchrl_qvirl

    absent = [name for name in torchrl_qvirl.__all__ if f"``{name}``" not in top and f":: {name}" not in top]
    assert not absent, f"top-level names missing from docs/api/torchrl_qvirl.rst: {absent}"
    index = (DOCS / "api" / "index.rst").read_text()
    pages = sorted(p.stem for p in (DOCS / "api").glob("*.rst") if p.stem != "index")
    assert all(f"\n   {page}\n" in index for page in pages), "an API page is missing from docs/api/index.rst"


#: What the documentation build writes into docs/ (git-ignored): not sources.
GENERATED = ("_build", "auto_tutorials", "sg_execution_times.rst")


def _doc_files() -> list[Path]:
    """README.md and every markdown, reStructuredText and Python source under docs/ (the pages, the API
    pages, the tutorials, conf.py), not what the build generates."""
    files = [ROOT / "README.md"]
    files += sorted(p for p in DOCS.rglob("*") if p.suffix in (".md", ".rst", ".py") and p.is_file()
                    and not set(p.relative_to(DOCS).parts) & set(GENERATED))
    return files


def test_dotted_names_in_readme_and_docs_import():
    files = _doc_files()
    assert len(files) >= 8, files
    assert {"guide.md", "index.md", "reproducing.md", "conf.py", "gridworld_posterior.py"} <= {p.name for p in files}
    names = {(path.relative_to(ROOT).as_posix(), name) for path in files for name in DOTTED.findall(path.read_text())}
    assert len(names) > 50, len(names)
    assert any(file == "README.md" for file, _ in names), "README.md names no torchrl_qvirl component"
    broken = sorted(f"{file}: {name}" for file, name in names if not resolves(name))
    assert not broken, "dotted names that do not import:\n" + "\n".join(broken)


def test_dotted_name_check_can_fail():
    assert resolves("torchrl_qvirl.envs.QVIRLReward") and resolves("torchrl_qvirl.QVIRLLoss.reward_posterior")
    assert not resolves("torchrl_qvirl.trainers.NoSuchTrainer")
    assert not resolves("torchrl_qvirl.no_such_module.thing")


@pytest.fixture(scope="module")
def conf():
    spec = importlib.util.spec_from_file_location("docs_conf", DOCS / "conf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_markdown_links_out_of_docs_are_rewritten(conf):
    """The guide's links to README.md and results/ resolve in the site: README.md is the index page,
    results/README.md the reproducing page, other files are shown as repository paths."""
    guide = DOCS / "guide.md"
    text = ("[README.md](../README.md), [results/](../results/README.md), "
            "[results/safety_study.md](../results/safety_study.md), [the study](../results/safety_study.md), "
            "[reproducing](reproducing.md#gridworlds-beside-mcmc-app-d), [pytorch/rl](https://github.com/pytorch/rl)")
    out = conf._rewrite_links(text, guide, guide)
    assert out == ("[README.md](index.md), [results/](reproducing.md), `results/safety_study.md`, "
                   "the study (`results/safety_study.md`), [reproducing](reproducing.md#gridworlds-beside-mcmc-app-d), "
                   "[pytorch/rl](https://github.com/pytorch/rl)")
    included = conf._rewrite_links("[docs/guide.md](docs/guide.md#a-first-run-on-cartpole)", ROOT / "README.md",
                                   DOCS / "index.md")
    assert included == "[docs/guide.md](guide.md#a-first-run-on-cartpole)"


def test_docstring_bars_are_escaped_outside_literals(conf):
    lines = ["R = Q - γ Σ_s' P(s'|s, a) Q(s', a')", "``a|b`` stays", "Form::", "", "    KL(q || p)", ">>> x | y",
             "after the block: p(a|s)"]
    conf._escape_bars(lines)
    assert lines == ["R = Q - γ Σ_s' P(s'\\|s, a) Q(s', a')", "``a|b`` stays", "Form::", "", "    KL(q || p)",
                     ">>> x | y", "after the block: p(a\\|s)"]


def test_make_docs_builds_with_warnings_as_errors_in_ci():
    makefile = (ROOT / "Makefile").read_text()
    target = makefile.split("\ndocs:", 1)[1].split("\n\n", 1)[0]
    assert "sphinx" in target and "-W" in target and "--keep-going" in target, target
    assert "make docs" in (ROOT / ".ci" / "run").read_text()
    pins = (ROOT / "constraints.txt").read_text()
    for package in ("sphinx", "furo", "sphinx-gallery", "myst-parser"):
        assert re.search(rf"^{package}==\S+$", pins, re.M), f"{package} has no pin in constraints.txt"
    tutorials = sorted(p.name for p in (DOCS / "tutorials").glob("*.py"))
    assert tutorials == ["cartpole_reward.py", "gridworld_posterior.py", "safety_apprentices.py"], tutorials


def test_reproducing_page_lists_every_reproduce_target():
    targets = sorted(set(re.findall(r"^(reproduce-[\w-]+):", (ROOT / "Makefile").read_text(), re.M)))
    assert len(targets) >= 5, targets
    page = (DOCS / "reproducing.md").read_text()
    missing = [t for t in targets if f"`make {t}`" not in page]
    assert not missing, f"docs/reproducing.md does not list {missing}"
    assert '```{include} ../results/README.md' in page  # the status table, read from results/README.md
