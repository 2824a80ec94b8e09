"""tools/gpu_wait.sh: a stage counts only if written since the stage file's last ``start`` line, so a
second run in the same RUNS_DIR is not taken as finished by the first run's ``done``."""
import subprocess
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "gpu_wait.sh"


def _wait_s(runs: Path, stage_lines: str, seconds: int = 1) -> float:
    (runs / "stage").write_text(stage_lines)
    t0 = time.monotonic()
    out = subprocess.run(["bash", str(SCRIPT), str(runs), str(seconds)], capture_output=True, text=True,
                         timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and out.stdout.startswith("== stages:\n" + stage_lines), out
    return time.monotonic() - t0


@pytest.mark.parametrize("lines, reached", [
    ("warm 1\ndone 2\n", True),                       # a file from before start lines existed
    ("start 1\nwarm 2\ndone 3\n", True),
    ("start 1\ndone 2\nstart 3\nwarm 4\n", False),    # the earlier run's done does not count
    ("start 1\ndone 2\nstart 3\nwarm 4\ndone 5\n", True),
    ("start 1\nwarm 2\n", False),
])
def test_gpu_wait_reads_the_stages_since_the_last_start(tmp_path, lines, reached):
    (tmp_path / "logs").mkdir()
    elapsed = _wait_s(tmp_path, lines)
    # not reached: it polls every 5 s until its 1 s are up; reached: it returns at once
    assert (elapsed < 4.0) if reached else (elapsed >= 4.5), (lines, elapsed)
