"""Whether the walker got back up after a fall at the start of its episode (most of them start with one).

    python -m warpmb.diagnose walker_getup STORE [EXPERIMENT ...]
    python -m warpmb.diagnose walker_getup --eval-dir DIR [DIR ...]

dm_control's walker starts each episode in a random pose and often falls within its first 30-60 control
steps, the true-model planner included (torso height 1.30 m at the start, 0.06-0.52 m at its lowest
on 2026-12-18's seeds 0 and 1); the true model stands up again within ~100 steps. For every
walker-walk / walker-stand / walker-run episode of a store's final records (or of `python -m
warpmb.evaluate --out` folders) this prints the normalized reward, the lowest torso height over the
first FALL steps, the first step from which the torso stays above UP m for HOLD steps (the walker
stands again; '-' when never) and the normalized reward from then on, the share of steps it is up,
and the reward and torso height of the last TAIL steps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..tasks import get_task
from . import prog
from .episode_tables import episode_table_cli

TASKS = ("walker-walk", "walker-stand", "walker-run")
HEIGHT = get_task("walker-walk").obs_slice("height")
"""The walker's torso height observation (the same slice on the three walker tasks)."""
UP = 1.1
"""Torso height [m] counted as standing (dm_control's stand reward is full above 1.2 m)."""
HOLD = 100
FALL = 100
TAIL = 250


def episode_stats(path: Path) -> dict:
    """Get-up statistics of one stored episode (observations (T+1, 25), rewards (T,))."""
    z = np.load(path)
    height = z["observations"][:-1, HEIGHT].ravel()  # (T,): the states the T actions were taken in
    r = z["rewards"]
    up = height > UP
    # first step i with up[i:i + HOLD] all true: the start of the first run of at least HOLD steps
    run, stood = 0, None
    for i, v in enumerate(up):
        run = run + 1 if v else 0
        if run == HOLD:
            stood = i - HOLD + 1
            break
    return dict(normalized=float(1000 * r.mean()), lowest=float(height[:FALL].min()), stood=stood,
                after=float(1000 * r[stood:].mean()) if stood is not None else float("nan"),
                up=float(up.mean()), tail=float(1000 * r[-TAIL:].mean()), tail_height=float(height[-TAIL:].mean()))


HEADER = (f"| normalized | lowest height, first {FALL} | stands from step | normalized from then "
          f"| up (> {UP} m) | last {TAIL} | height, last {TAIL} |")


def row(path: Path) -> str:
    """The statistics' cells of one episode's table row."""
    s = episode_stats(path)
    stood, after = ("-", "-") if s["stood"] is None else (str(s["stood"]), f"{s['after']:.0f}")
    return (f"| {s['normalized']:.1f} | {s['lowest']:.2f} | {stood} | {after} | {s['up']:.2f} | {s['tail']:.0f} "
            f"| {s['tail_height']:.2f} |")


def main(argv: list[str] | None = None) -> int:
    return episode_table_cli(__doc__.splitlines()[0], TASKS, HEADER, row, argv, prog=prog("walker_getup"))


if __name__ == "__main__":
    raise SystemExit(main())
