"""Markdown tables of a run folder: per-level returns, training, planning.

    python -m warpmb.diagnose summarize_runs RUNS_DIR [--out FILE]

A run folder is laid out as ``scripts/learned-models.sh`` writes it: RUNS_DIR/data/<task>/level_<k>.npz
(``python -m warpmb.collect --out``), RUNS_DIR/models/<name>.pt checkpoints (``python -m warpmb.train
--out``) and RUNS_DIR/eval/<run>/summary.json (``python -m warpmb.evaluate --out``); missing pieces
are skipped (a run still in progress).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ..storage import read_input, write_text
from . import prog


def _level_meta(f: Path) -> dict:
    with np.load(f) as z:
        return json.loads(str(z["meta"]))


def level_table(runs: Path) -> list[str]:
    lines = ["| task | level | episodes x steps | return min / mean / max | collect wall [s] |",
             "|---|---:|---|---|---:|"]
    for d in sorted((runs / "data").glob("*")):
        for f in sorted(d.glob("level_*.npz")):
            m = read_input(f, _level_meta, "level file")
            lines.append(f"| {m['task']} | {m['level']} | {m['n_episodes']} x {m['max_steps']} | "
                         f"{m['return_min']:.1f} / {m['return_mean']:.1f} / {m['return_max']:.1f} | "
                         f"{m['wall_time_s']:.0f} |")
    return lines


def train_table(runs: Path) -> list[str]:
    lines = ["| checkpoint | updates | train time [s] | updates/s | final loss |", "|---|---:|---:|---:|---:|"]
    for f in sorted((runs / "models").glob("*.pt")):
        ck = read_input(f, lambda q: torch.load(q, map_location="cpu", weights_only=False), "checkpoint")
        n, t = ck["updates_done"], ck["train_time_s"]
        loss = ck["history"][-1]["loss"] if ck["history"] else float("nan")
        lines.append(f"| {f.stem} | {n} | {t:.0f} | {n / max(t, 1e-9):.0f} | {loss:.4g} |")
    return lines


def eval_table(runs: Path) -> list[str]:
    lines = ["| run | episodes x steps | normalized reward mean (p20 / p80) | mse | reward discrepancy | "
             "diverged | wall [s] |", "|---|---|---|---:|---:|---:|---:|"]
    for f in sorted((runs / "eval").glob("*/summary.json")):
        s = read_input(f, lambda q: json.loads(q.read_text()), "summary")
        mse = f"{s['mse']:.3g}" if s.get("mse") is not None else "-"
        disc = f"{s['reward_discrepancy_mean']:+.3f}" if s.get("reward_discrepancy_mean") is not None else "-"
        lines.append(f"| {f.parent.name} | {len(s['episodes'])} x {s['episodes'][0]['steps']} | "
                     f"{s['normalized_reward_mean']:.1f} ({s['normalized_reward_p20']:.1f} / "
                     f"{s['normalized_reward_p80']:.1f}) | {mse} | {disc} | {s['n_diverged']} | "
                     f"{s['wall_time_s']:.0f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog("summarize_runs"), description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if not args.runs.is_dir():
        p.error(f"{args.runs} is not a directory")
    try:
        text = "\n".join(["## Datasets", *level_table(args.runs), "", "## Training", *train_table(args.runs), "",
                          "## Planning", *eval_table(args.runs), ""])
    except ValueError as e:  # a damaged file: named
        p.error(str(e))
    print(text)
    if args.out:
        write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
