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


def _section_code(title: str) -> str:
    text = README.read_text()
    section = text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, f"README's {title} has no python block"
    return blocks[0]


def test_readme_cartpole_example_runs(capsys, tmp_path, monkeypatch):
    """The newcomer's example: encoder + loss + replay + actor on CartPole from one trajectory reaches
    the expert's return, and the saved posterior becomes the env's reward."""
    root = README.parent
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demos").symlink_to(root / "demos")
    exec(compile(_section_code("A first run on CartPole"), str(README), "exec"), {})
    printed = capsys.readouterr().out.strip().splitlines()
    assert float(printed[-2]) >= 450.0  # one trajectory, 2000 steps: at (or near) the expert's 500
    rewards = eval(printed[-1])
    assert len(rewards) == 5 and all(r != 1.0 for r in rewards)  # the env's +1 was replaced
    assert (tmp_path / "models" / "cartpole_qvirl" / "model.json").exists()
