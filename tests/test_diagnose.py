"""python -m warpmb.diagnose: --help lists every diagnostic with its docstring's first line, NAME --help
reaches that diagnostic's own parser, an unknown or missing NAME exits with code 2 naming what is
allowed. (Each diagnostic's own tests: test_finger_trap, test_walker_getup, test_head_probe, and the
mse_by_dim and plan_disagreement tests in test_pipeline.)"""

import importlib
import subprocess
import sys

import pytest

from warpmb.diagnose import DIAGNOSTICS
from warpmb.diagnose.__main__ import main


def test_help_lists_every_diagnostic_with_its_docstring_line(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, line in DIAGNOSTICS.items():
        module = importlib.import_module(f"warpmb.diagnose.{name}")
        assert " ".join(module.__doc__.split("\n\n")[0].split()) == line, name
        assert callable(module.main)
        assert any(row.split() == [name, *line.split()] for row in out.splitlines()), name


@pytest.mark.parametrize("name", list(DIAGNOSTICS))
def test_each_diagnostic_help_goes_to_its_own_parser(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m warpmb.diagnose {name} ")


def test_unknown_or_missing_name_exits_2_naming_what_is_allowed(capsys):
    assert main(["finger_traps"]) == 2
    err = capsys.readouterr().err
    assert err == ("python -m warpmb.diagnose: error: unknown diagnostic 'finger_traps'; allowed: "
                   + ", ".join(DIAGNOSTICS) + "\n")
    assert main([]) == 2
    assert "give a diagnostic NAME, one of finger_trap, walker_getup" in capsys.readouterr().err


def test_a_hyphenated_name_is_the_same_diagnostic(tmp_path, capsys):
    (tmp_path / "runs" / "data").mkdir(parents=True)
    assert main(["summarize-runs", str(tmp_path / "runs")]) == 0
    assert capsys.readouterr().out.startswith("## Datasets\n")


def test_runs_as_a_module():
    r = subprocess.run([sys.executable, "-m", "warpmb.diagnose", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "plan_disagreement" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "warpmb.diagnose", "bogus"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown diagnostic 'bogus'" in r.stderr
