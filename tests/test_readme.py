"""The README's quick-start example runs as documented."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _quick_start_code() -> str:
    text = README.read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, "README's Quick start has no python block"
    return blocks[0]


def test_readme_quick_start_runs(capsys):
    namespace: dict = {}
    exec(compile(_quick_start_code(), str(README), "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()
    assert float(printed[0]) == 1.0  # the fitted posterior explains every demonstrated action
    actions = eval(printed[1])
    assert len(actions) >= 1 and all(a in (0, 1, 2, 3) for a in actions)
    # the risk-averse apprentice starts like the expert: down from the start state 0
    assert actions[0] == 2
