"""The README as a user meets it: its agent example runs as printed, its set-up commands are what CI runs,
its headline table is what the published records give, every command of its table answers --help, and
its first run runs as written on the CPU and writes what it says. (Every command the README and docs
show parses: tests/test_docs.py.)"""

import json
import os
import pathlib
import re
import subprocess
import sys
import time

import pytest

from tests.test_docs import help_text, shown_commands
from warpmb import published

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _section(title: str) -> str:
    return README.read_text().split(f"## {title}", 1)[1].split("\n## ", 1)[0]


def test_readme_agent_example_runs(capsys):
    code = re.search(r"```python\n(.*?)```", _section("The agent on its own"), re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert "dm_control return after 1 s" in capsys.readouterr().out
    assert scope["agent"].n_plans == 100
    assert scope["total"] > 0.0


def test_readme_quick_start_has_the_two_commands():
    text = README.read_text()
    assert 'pip install -e ".[report]" && python -m warpmb.bench' in text
    assert 'pip install -e ".[test]" && pytest' in text
    assert 'pip install -e ".[test]" && pytest' in (README.parent / ".ci" / "run").read_text()


def test_readme_fits_a_few_screens_and_starts_with_what_it_found():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    first_screen = "\n".join(text.splitlines()[:40])
    assert "| task | true model | det. ensemble | stoch. ensemble |" in first_screen
    assert "docs/results.md" in first_screen


def test_the_headline_table_is_what_the_published_records_give():
    study = published.Study.load(ROOT / "results" / "det-vs-stoch_h200_2026-12-20")
    table = published.table_headline(study.records, study).splitlines()
    text = README.read_text()
    start = text.index(table[0])
    assert text[start:].splitlines()[:len(table)] == table
    assert {r["device_name"] for r in study.records if r.get("final")} == {"NVIDIA H200", "NVIDIA H100 80GB HBM3"}
    assert "NVIDIA H200, 2026-12-20" in text and "NVIDIA H100, 2026-12-16" in text


def test_the_learner_table_is_what_the_medium_studies_give():
    records = []
    for name in ("data-source-learner-finger-medium_h100_2026-12-22", "data-source-learner-walker-medium_h100_2026-12-22"):
        study = published.Study.load(ROOT / "results" / name)
        records += study.records
    table = published.table_headline(records, study).splitlines()
    assert table[0] == "| task | det. ensemble | stoch. ensemble |" and len(table) == 4
    text = README.read_text()
    start = text.index("\n".join(table[:2]) + "\n| finger-spin")
    assert text[start:].splitlines()[:len(table)] == table
    assert {r["device_name"] for r in records if r.get("final")} == {"NVIDIA H100 80GB HBM3"}
    assert "walker 25 s; NVIDIA H100, 2026-12-22):" in text[:start]


def test_every_command_of_the_table_answers_help():
    commands = re.findall(r"^\| `python -m warpmb\.(\w+)", _section("Commands"), re.M)
    assert commands == ["collect", "train", "evaluate", "ablate", "report", "render", "bench", "warmup",
                        "tiling_table", "diagnose"]
    for command in commands:
        assert help_text(command).startswith(f"usage: python -m warpmb.{command}"), command


def test_the_first_run_runs_as_written_and_writes_what_it_says(tmp_path):
    """The README's first run, on the CPU in a fresh folder: about a minute on 2 cores."""
    commands = shown_commands(_section("A first run"))
    assert commands == ["python -m warpmb.ablate det-vs-stoch --tasks cartpole-swingup --seeds 1 --device cpu "
                        "--out runs/first", "python -m warpmb.report runs/first"]
    env = dict(os.environ, WARP_CACHE_PATH=os.environ.get("WARP_CACHE_PATH", str(ROOT / ".warp_cache")),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    for command in commands:
        done = subprocess.run([sys.executable, *command.split()[1:]], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, f"{command}:\n{done.stderr[-3000:]}"
    wall = time.perf_counter() - t0
    out = tmp_path / "runs" / "first"
    records = sorted(p.relative_to(out / "records" / "det-vs-stoch").as_posix()
                     for p in (out / "records" / "det-vs-stoch").glob("*/*.json"))
    assert records == [f"smoke-cartpole-swingup-{m}-seed0/{c}.json"
                       for m, c in (("det", "u00000015"), ("det", "u00000030"), ("stoch", "u00000015"),
                                    ("stoch", "u00000030"), ("true", "true"))]
    rec = json.loads((out / "records" / "det-vs-stoch" / records[1]).read_text())
    assert rec["final"] and len(rec["episode_rewards"]) == 1 and rec["mse"] > 0
    for folder in ("data", "models", "evals", "logs"):
        assert (out / folder).is_dir(), folder
    index = (out / "report" / "index.md").read_text()
    assert "![det-vs-stoch-smoke-curves](det-vs-stoch-smoke-curves.png)" in index
    assert (out / "report" / "det-vs-stoch-smoke-curves.png").stat().st_size > 5000
    if wall > 300:  # "about a minute": on a loaded 2-core machine it may take longer, but not this long
        pytest.fail(f"the first run took {wall:.0f} s")
