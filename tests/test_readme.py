"""The README's agent example runs as printed; the quick start is what CI runs."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_agent_example_runs(capsys):
    text = README.read_text()
    section = text.split("## The agent on its own", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert "dm_control return after 1 s" in capsys.readouterr().out
    assert scope["agent"].n_plans == 100
    assert scope["total"] > 0.0


def test_readme_quick_start_has_the_two_commands():
    text = README.read_text()
    assert "pip install -e . && python -m warpmb.bench" in text
    assert 'pip install -e ".[test]" && pytest' in text
    assert 'pip install -e ".[test]" && pytest' in (README.parent / ".ci" / "run").read_text()
