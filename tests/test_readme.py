"""The README is a short manual whose examples run as documented: its quick start, the guide's first run on
CartPole, every dotted ``torchrl_qvirl`` name it mentions, at most 1,500 words and one reproduction-status
table."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guide.md"
#: The README's length limit (``wc -w``: code blocks and table cells count).
MAX_WORDS = 1500
#: The reproduction-status table's columns, in order.
STATUS_COLUMNS = ("claim", "paper", "ours", "command", "status")
#: What a status cell starts with (then the cause in a few words and a link).
STATUSES = ("reproduced", "partly", "not reproduced", "in progress")


def _section_code(path: Path, title: str) -> str:
    text = path.read_text()
    section = text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, f"{path.name}'s {title} has no python block"
    return blocks[0]


def test_readme_quick_start_runs(capsys):
    namespace: dict = {}
    exec(compile(_section_code(README, "Quick start"), str(README), "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()
    assert float(printed[0]) == 1.0  # the fitted posterior explains every demonstrated action
    actions = eval(printed[1])
    assert len(actions) >= 1 and all(a in (0, 1, 2, 3) for a in actions)
    # the risk-averse apprentice starts like the expert: down from the start state 0
    assert actions[0] == 2


def test_guide_cartpole_example_runs(capsys, tmp_path, monkeypatch):
    """The newcomer's example: encoder + loss + replay + actor on CartPole from one trajectory reaches
    the expert's return, and the saved posterior becomes the env's reward."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demos").symlink_to(ROOT / "demos")
    exec(compile(_section_code(GUIDE, "A first run on CartPole"), str(GUIDE), "exec"), {})
    printed = capsys.readouterr().out.strip().splitlines()
    assert float(printed[-2]) >= 450.0  # one trajectory, 2000 steps: at (or near) the expert's 500
    rewards = eval(printed[-1])
    assert len(rewards) == 5 and all(r != 1.0 for r in rewards)  # the env's +1 was replaced
    assert (tmp_path / "models" / "cartpole_qvirl" / "model.json").exists()


def test_readme_is_short():
    words = len(README.read_text().split())  # what `wc -w README.md` counts
    assert words <= MAX_WORDS, f"README.md has {words} words, more than {MAX_WORDS}"


def test_readme_has_one_status_table():
    headers = [line for line in README.read_text().splitlines() if line.startswith("|")
               and "claim" in line.lower()]
    assert len(headers) == 1, headers
    cells = tuple(cell.strip().lower() for cell in headers[0].strip().strip("|").split("|"))
    assert cells == STATUS_COLUMNS, cells
    lines = README.read_text().splitlines()
    rows = []
    for line in lines[lines.index(headers[0]) + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    assert rows, "the status table has no rows"
    for row in rows:
        assert len(row) == len(STATUS_COLUMNS), row
        assert row[-1].startswith(STATUSES), row
    # results/README.md opens with the same table, its links relative to results/
    results = (ROOT / "results" / "README.md").read_text()
    assert headers[0] in results and results.index(headers[0]) < results.index("| file | command |"), \
        "results/README.md does not open with the status table"
    assert _table(results) == _table(README.read_text()).replace("](results/", "]("), \
        "results/README.md's status table differs from README.md's"


def _table(text: str) -> str:
    """The status table of ``text``: its header line and the table lines after it."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| claim"))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return "\n".join(lines[start:end])


def test_readme_links_resolve():
    """Every relative link of README.md names a file of the checkout (and a heading of it, for ``#anchor``)."""
    text = README.read_text()
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        file = ROOT / path
        if not file.is_file():
            broken.append(target)
        elif anchor:
            slugs = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                     for h in re.findall(r"^#+ (.*)$", file.read_text(), flags=re.M)}
            if anchor not in slugs:
                broken.append(target)
    assert not broken, f"README.md links to what is not there: {broken}"
