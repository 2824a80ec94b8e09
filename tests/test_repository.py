"""The tracked tree speaks of warpmb alone: none of the words of the removed tools/ scripts and no
references to those scripts, and every scripts/*.sh a plain command list whose warpmb options exist.
This file is the only one that holds their patterns."""

from __future__ import annotations

import importlib
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SELF = Path(__file__).resolve().relative_to(ROOT).as_posix()

REMOVED_WORDS = (  # what the removed scripts said (case-insensitive patterns)
    r"\bdevice[ -]time\b", r"\bstage\.sh\b", r"\bgpu_wait", r"\bdevice_setup", r"\bstage_device", r"/tmp/pkg\b",
    r"(?<![\w.])\.device/", r"\bgpu_collect_files", r"\bmps-pipe\b",
)
TOOLS_PATH = r"(?<![\w./-])tools/[\w.-]+"
"""A path under the removed tools/ folder (``setuptools`` and ``foo/tools/`` are not)."""


def _tracked_text_files() -> list[tuple[str, str]]:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    out = []
    for name in names.decode().split("\0"):
        path = ROOT / name
        if not name or name == SELF or not path.is_file():  # (a file deleted in the work tree)
            continue
        data = path.read_bytes()
        if b"\0" in data:  # binary (figures)
            continue
        out.append((name, data.decode("utf-8", errors="replace")))
    return out


def _hits(patterns: tuple[str, ...]) -> list[str]:
    compiled = {p: re.compile(p, re.IGNORECASE) for p in patterns}
    hits = []
    for name, text in _tracked_text_files():
        for i, line in enumerate(text.splitlines(), 1):
            for word, pattern in compiled.items():
                if pattern.search(line):
                    hits.append(f"{name}:{i}: {word!r}: {line.strip()[:160]}")
    return hits


@pytest.fixture(scope="module")
def in_git_checkout():
    if subprocess.run(["git", "rev-parse"], cwd=ROOT, capture_output=True).returncode != 0:
        pytest.fail(f"{ROOT} is not a git checkout: this test reads `git ls-files`")


def test_no_tracked_file_uses_the_removed_scripts_words(in_git_checkout):
    hits = _hits(REMOVED_WORDS)
    assert not hits, "words of the removed tools/ scripts in tracked files:\n" + "\n".join(hits)


def test_no_tracked_file_refers_to_the_removed_tools_folder(in_git_checkout):
    tracked = subprocess.run(["git", "ls-files", "tools"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert not tracked, f"tools/ still holds tracked files:\n{tracked}"
    hits = _hits((TOOLS_PATH,))
    assert not hits, ("references to tools/ (gone: the analyses are python -m warpmb.diagnose NAME, the studies "
                      "scripts/*.sh, AOT compiling python -m warpmb.warmup --aot):\n" + "\n".join(hits))


SCRIPTS = sorted((ROOT / "scripts").glob("*.sh"))


def _commands(script: Path) -> list[tuple[str, list[str]]]:
    """(module, the options after it) of every ``python -m warpmb.MODULE`` in the script, also through a
    bash array that holds one (``bench=(python -m warpmb.bench ...)`` then ``"${bench[@]}" --opt``);
    ``diagnose NAME`` is the module ``diagnose.NAME``."""
    text = re.sub(r"\\\n", " ", script.read_text())
    lines = [ln.split(" #")[0] for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    arrays = {m.group(1): m.group(2) for ln in lines
              for m in [re.search(r"\b(\w+)=\(python -m warpmb\.(\w+)", ln)] if m}
    found = []
    for ln in lines:
        starts = [(m.start(), m.end(), m.group(1)) for m in re.finditer(r"python -m warpmb\.(\w+)", ln)]
        starts += [(m.start(), m.end(), arrays[m.group(1)]) for m in re.finditer(r'"\$\{(\w+)\[@\]\}"', ln)
                   if m.group(1) in arrays]
        for start, end, module in sorted(starts):
            rest = ln[end:]
            if module == "diagnose":
                name, rest = rest.split(None, 1)
                module = f"diagnose.{name}"
            found.append((module, re.findall(r"(?<![\w-])--[a-z][\w-]*", rest)))
    return found


def _help(module: str, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        importlib.import_module(f"warpmb.{module}").main(["--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_there_are_study_scripts():
    assert {s.name for s in SCRIPTS} >= {"det-vs-stoch-small.sh", "bench.sh", "profile-ncu.sh"}
    listed = (ROOT / "scripts" / "README.md").read_text()
    assert all(f"scripts/{s.name} OUT_DIR" in listed for s in SCRIPTS), "scripts/README.md: one line per script"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda s: s.name)
def test_a_study_script_is_a_plain_command_list(script, capsys):
    """Strict bash, a header comment saying what it runs, the output folder as its argument (refused
    without it), and only options its warpmb commands have."""
    text = script.read_text()
    assert text.startswith("#!/usr/bin/env bash\n# ") and "\nset -euo pipefail\n" in text
    assert len(re.match(r"#!.*\n((?:#.*\n)*)", text).group(1).splitlines()) >= 2, "a header comment"
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode != 0 and f"usage: bash scripts/{script.name} OUT_DIR" in r.stderr
    commands = _commands(script)
    assert commands, f"{script.name} runs no python -m warpmb command"
    helps: dict[str, str] = {}
    for module, options in commands:
        if module not in helps:
            helps[module] = _help(module, capsys)
        unknown = [o for o in options if not re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", helps[module])]
        assert not unknown, f"{script.name}: python -m warpmb.{module} has no {', '.join(unknown)}"


@pytest.mark.parametrize("script, args, message", [
    ("bench.sh", ["nope"], "part nope is not known; allowed: learned tilings stoch tf32 mathdx stage0 auto true mixed peers"),
    ("data-source-small.sh", ["--models", "gauss"], "--models gauss is not allowed; allowed: det, stoch"),
    ("data-source-small.sh", ["--frobnicate"], "unknown option --frobnicate"),
    ("precision-study.sh", ["--models", "gauss"], "--models gauss is not allowed; allowed: det, stoch"),
    ("precision-study.sh", ["--workers", "0"], "--workers 0 is not allowed; allowed: a whole number >= 1"),
    ("precision-study.sh", ["--frobnicate"], "unknown option --frobnicate"),
])
def test_a_study_script_refuses_a_bad_option_before_running_anything(script, args, message, tmp_path):
    """Exit code 2 and a line naming the value and what is allowed; nothing is written (no python runs)."""
    out = tmp_path / "out"
    r = subprocess.run(["bash", str(ROOT / "scripts" / script), str(out), *args], capture_output=True, text=True,
                       timeout=30, cwd=ROOT)
    assert r.returncode == 2 and message in r.stderr and f"usage: bash scripts/{script} OUT_DIR" in r.stderr
    assert not out.exists()
