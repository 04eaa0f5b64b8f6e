"""Sphinx configuration of the torchrl-qvirl documentation (``make docs``: furo theme, autodoc of every
exported name, MyST for the markdown pages, sphinx-gallery for the tutorials under ``docs/tutorials``)."""
from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))  # the package, also without an installed copy

import torchrl_qvirl  # noqa: E402

project = "torchrl-qvirl"
author = "torchrl-qvirl contributors"
copyright = "torchrl-qvirl contributors"
release = version = torchrl_qvirl.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "tutorials/GALLERY_HEADER.rst", "auto_tutorials/*.ipynb", "auto_tutorials/*.py",
                    "auto_tutorials/*.zip", "auto_tutorials/*.md5", "auto_tutorials/*.json"]

html_theme = "furo"
html_title = f"torchrl-qvirl {release}"

# autodoc: the docstrings are Google style (Args:, Keyword Args:, Returns:, Examples:)
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "signature"
python_maximum_signature_line_length = 100
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # "Attributes:" as fields, not attribute entries that would duplicate dataclass fields
napoleon_custom_sections = [("Keyword Args", "params_style")]

# MyST: the guide's and the README's heading anchors (``guide.md#a-first-run-on-cartpole``)
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

sphinx_gallery_conf = {
    "examples_dirs": "tutorials",
    "gallery_dirs": "auto_tutorials",
    "filename_pattern": r"\.py$",  # every tutorial runs when the docs build
    "within_subsection_order": "FileNameSortKey",
    "abort_on_example_error": True,  # a failing tutorial fails the build
    "download_all_examples": False,
    "remove_config_comments": True,
    "show_memory": False,
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "default_thumb_file": None,
}
os.environ.setdefault("MPLBACKEND", "Agg")


# Links of the markdown pages to files outside docs/ (README.md, results/...): README.md is this site's
# index, results/README.md its "Reproducing the paper" page; any other file is shown as its path in the
# repository, since the site does not hold it.
_SITE_PAGES = {"README.md": "index", "results/README.md": "reproducing"}
_LINK = re.compile(r"(?<!!)\[([^\]]+)\]\(([^)\s]+)\)")


def _rewrite_links(text: str, source: Path, current_doc: Path) -> str:
    def replace(match: re.Match) -> str:
        label, target = match.group(1), match.group(2)
        if re.match(r"[a-z]+://|#|mailto:", target):
            return match.group(0)
        path, _, anchor = target.partition("#")
        resolved = (source.parent / path).resolve()
        try:
            inside_docs = resolved.relative_to(DOCS)
        except ValueError:
            inside_docs = None
        if inside_docs is not None:  # a page of this site: a link relative to the page being built
            rel = os.path.relpath(DOCS / inside_docs, current_doc.parent)
            return f"[{label}]({rel}{'#' + anchor if anchor else ''})"
        try:
            repo_path = resolved.relative_to(ROOT).as_posix()
        except ValueError:
            return match.group(0)
        page = _SITE_PAGES.get(repo_path) or _SITE_PAGES.get(f"{repo_path}/README.md")
        if page is not None:
            rel = os.path.relpath(DOCS / page, current_doc.parent)
            return f"[{label}]({rel}.md{'#' + anchor if anchor else ''})"
        shown = label.strip("`")
        return f"`{repo_path}`" if shown.rstrip("/") in (repo_path, repo_path.rstrip("/")) else f"{label} (`{repo_path}`)"

    return _LINK.sub(replace, text)


def _on_source_read(app, docname, source):
    path = Path(app.env.doc2path(docname))
    if path.suffix == ".md":
        source[0] = _rewrite_links(source[0], path, path)


def _on_include_read(app, relative_path, parent_docname, content):
    path = (DOCS / relative_path).resolve() if not Path(relative_path).is_absolute() else Path(relative_path)
    if path.suffix == ".md":
        content[0] = _rewrite_links(content[0], path, Path(app.env.doc2path(parent_docname)))


# The ``#:`` comment of a constant re-exported by a package __init__ lives in the submodule that defines it;
# autodoc only reads the comments of the module it documents, so look the constant up where it is defined.
def _attribute_docs() -> dict[tuple[str, str], list[str]]:
    from sphinx.pycode import ModuleAnalyzer

    docs = {}
    for info in pkgutil.walk_packages(torchrl_qvirl.__path__, "torchrl_qvirl."):
        try:
            analyzer = ModuleAnalyzer.for_module(info.name)
            analyzer.analyze()
        except Exception:  # a module that cannot be analysed has no comments to offer
            continue
        for (scope, name), lines in analyzer.attr_docs.items():
            if scope == "":
                docs.setdefault((info.name, name), list(lines))
    return docs


_ATTR_DOCS: dict | None = None


def _defining_docs(name: str, obj) -> list[str] | None:
    global _ATTR_DOCS
    if _ATTR_DOCS is None:
        _ATTR_DOCS = _attribute_docs()
    short = name.rsplit(".", 1)[-1]
    for (module_name, attr), doc in _ATTR_DOCS.items():
        if attr == short and getattr(importlib.import_module(module_name), attr, None) is obj:
            return doc
    return None


# A ``|`` in prose (``P(s'|s, a)``, ``KL(q || p)``) reads as a substitution reference to docutils; it is
# escaped outside inline literals, literal blocks (after ``::``), doctest lines and tables.
_INLINE_LITERAL = re.compile(r"(``.+?``)")


def _escape_bars(lines: list[str]) -> None:
    literal_indent = None
    for i, line in enumerate(lines):
        stripped = line.lstrip()
        indent = len(line) - len(stripped)
        if literal_indent is not None:
            if stripped and indent <= literal_indent:
                literal_indent = None
            else:
                continue
        if line.rstrip().endswith("::"):
            literal_indent = indent
        if "|" not in line or stripped.startswith((">>>", "...", "|", "+")):
            continue
        parts = _INLINE_LITERAL.split(line)
        lines[i] = "".join(part if part.startswith("``") else re.sub(r"(?<!\\)\|", r"\\|", part) for part in parts)


def _on_process_docstring(app, what, name, obj, options, lines):
    if what == "data":  # a constant: its ``#:`` comment, not the docstring of its type (dict, tuple, float)
        doc = _defining_docs(name, obj)
        if doc is not None:
            lines[:] = doc
        elif type(obj).__doc__ and "\n".join(lines).strip() == inspect.cleandoc(type(obj).__doc__):
            lines[:] = []
    _escape_bars(lines)


def setup(app):
    app.connect("source-read", _on_source_read)
    app.connect("include-read", _on_include_read)
    app.connect("autodoc-process-docstring", _on_process_docstring)
    return {"parallel_read_safe": True}
