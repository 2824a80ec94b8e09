"""How low the walker's torso goes in each level of three datasets (the share of recorded states
below 0.5 m and 0.8 m torso height, and of episodes that fall below 0.5 m at least once), and how
often a low state is followed by a get-up (torso back above 1.0 m later in the same episode).

    python results/colored_noise_walker_cpu_2026-12-18/data_coverage.py DIR [DIR ...]   # DIR/walker-walk
"""

from __future__ import annotations

import sys

import numpy as np

from warpmb.data import Dataset
from warpmb.tasks import get_task


HEIGHT = get_task("walker-walk").obs_slice("height")
"""The walker's torso height observation."""


def main(dirs: list[str]) -> None:
    print("| dataset | level | states < 0.5 m | states < 0.8 m | episodes below 0.5 m | low states (< 0.8 m) followed by > 1.0 m |")
    print("|---|---|---|---|---|---|")
    for d in dirs:
        ds = Dataset.load(f"{d}/walker-walk")
        for lv in sorted(ds.levels):
            h = ds.levels[lv].obs[..., HEIGHT][..., 0]  # (episodes, steps + 1)
            later_max = np.maximum.accumulate(h[:, ::-1], axis=1)[:, ::-1]  # max over this step and after
            low = h < 0.8
            up = (low & (later_max > 1.0)).sum() / max(1, low.sum())
            print(f"| {d} | {lv} | {np.mean(h < 0.5):.2f} | {np.mean(low):.2f} | {np.mean(h.min(1) < 0.5):.2f} | {up:.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
