"""The code describes the software and its measurements, not how it was made: no work sittings,
sessions or numbered stops, no references to issues, no study labels (H1-H5) in the tracked (and new, not yet
committed) files of the covered folders: the package, recipes, scripts, tests, benchmarks, README.md, docs/ and
results/."""
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The folders (and files) whose tracked and new files are checked.
COVERED = ("torchrl_qvirl", "recipes", "scripts", "tests", "benchmarks", "README.md", "results", "docs")
_ORDINALS = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|"
             "fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth|[0-9]+(?:st|nd|rd|th)")
#: What a diary mention looks like. "stop" alone is software (early stopping, ``stop()``, a rollout that
#: stops), so only a counted stop is one; "H1"... inside brackets is a tensor shape and is not checked.
PATTERNS = {
    "a work sitting": re.compile(r"\bsittings?\b", re.I),
    "a work session": re.compile(r"(?<!\.)\bsessions?\b", re.I),
    "a counted stop": re.compile(rf"\b(?:{_ORDINALS}|next|last|previous|earlier|later)\s+(?:stop|sitting|session)s?\b(?!\()"
                                 r"|\bstop\s*#\d+", re.I),
    "an issue": re.compile(r"\bissues?\s*#?[0-9]+\b|\bissue's\b|\b(?:the|this|that|an|open|safety)\s+issues?\b"
                           r"|\(issue\b", re.I),
    "a study label": re.compile(r"\bH[1-5]\b"),
    "a round of work": re.compile(r"\bround[- ](?:one|two|three|[0-9]+)\b", re.I),
}
_SHAPE = re.compile(r"\[[^\[\]]*\]")


def _kinds(line: str) -> list[str]:
    """The kinds of diary mention in ``line``."""
    return [kind for kind, pattern in PATTERNS.items()
            if pattern.search(_SHAPE.sub("", line) if kind == "a study label" else line)]


def _tracked_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--", *COVERED],
                         cwd=ROOT, capture_output=True, check=True)
    this = Path(__file__).resolve()  # its patterns would match themselves
    names = sorted({n for n in out.stdout.decode().split("\0") if n})
    return [p for p in (ROOT / n for n in names) if p.is_file() and p != this]


def diary_hits(paths) -> list[str]:
    hits = []
    for path in paths:
        data = path.read_bytes()
        if b"\0" in data:  # binary
            continue
        for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), 1):
            for kind in _kinds(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {kind}: {line.strip()[:160]}")
    return hits


def test_patterns_tell_diary_from_software():
    diary = ["(the eighteenth stop)", "measured in a later sitting", "issue #12 part 4", "the Safety issue's H4",
             "(H3, results/safety_study.md)", "this session", "under the round-one defaults", "stop #3"]
    software = ["training stops early once eval.stop_return is reached", "a rollout stops at the terminal step",
                "``stop()`` (checked after every step)", "stopped_at", "# [n, N, H1]", "the first stop() call",
                "requests.Session()", "(no early stop)", "h1: int = 10"]
    assert all(_kinds(line) for line in diary), [line for line in diary if not _kinds(line)]
    assert not any(_kinds(line) for line in software), [line for line in software if _kinds(line)]


def test_no_diary_in_the_covered_folders():
    files = _tracked_files()
    assert files, "git ls-files listed nothing"
    hits = diary_hits(files)
    assert not hits, f"{len(hits)} diary mentions:\n" + "\n".join(hits)
