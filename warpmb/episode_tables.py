"""Per-episode tables over stored evaluation episodes, shared by the diagnostics in tools/
(finger_trap.py, walker_getup.py): the CLI that takes an ablation store or evaluation folders, the
episodes it selects, and the markdown table.

    python tools/finger_trap.py STORE [EXPERIMENT ...]  |  --eval-dir DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Callable, Iterable

from .results import Store


def stored_episodes(eval_dir: Path) -> dict[int, Path]:
    """The ``episode_<i>.npz`` files of an evaluation folder by index (other files ignored)."""
    out = {}
    for q in eval_dir.glob("episode_*.npz"):
        m = re.fullmatch(r"episode_(\d+)", q.stem)
        if m:
            out[int(m.group(1))] = q
    return out


def _missing(eval_dir: Path, n: int) -> list[int]:
    have = stored_episodes(eval_dir)
    return [i for i in range(n) if i not in have]


def episode_table_cli(description: str, tasks: Iterable[str], header: str,
                      row: Callable[[Path], str], argv: list[str] | None = None) -> int:
    """Parses ``STORE [EXPERIMENT ...]`` or ``--eval-dir DIR ...`` and prints one markdown row per
    stored episode of ``tasks``: a store's final records (led by experiment, [task,] setting, seed) or
    ``python -m warpmb.evaluate --out`` folders (led by folder, seed). ``header`` is the statistics'
    part of the header row ("| a | b |"); ``row(episode_path)`` gives that part of a row."""
    tasks = tuple(tasks)
    p = argparse.ArgumentParser(description=description)
    p.add_argument("store", type=Path, nargs="?", help="an ablation store (python -m warpmb.ablate --out)")
    p.add_argument("experiments", nargs="*", help="the store's experiments to read (default: all)")
    p.add_argument("--eval-dir", type=Path, nargs="+", default=[], metavar="DIR",
                   help="evaluation folders (python -m warpmb.evaluate --out) instead of a store")
    a = p.parse_args(argv)
    if a.eval_dir and a.store is not None:
        p.error(f"give a store or --eval-dir, not both (got store {a.store} and --eval-dir)")
    if not a.eval_dir and a.store is None:
        p.error("give a store (STORE [EXPERIMENT ...]) or --eval-dir DIR [DIR ...]")
    task_cell = len(tasks) > 1
    sources: list[tuple[str, Path, int]] = []  # (leading cells, evaluation folder, episodes)
    if a.eval_dir:
        lead = ("evaluation", "seed")
        for d in a.eval_dir:
            f = d / "summary.json"
            if not f.is_file():
                p.error(f"--eval-dir {d}: no summary.json (expected a `python -m warpmb.evaluate --out` folder)")
            s = json.loads(f.read_text())
            if s.get("task") not in tasks:
                p.error(f"--eval-dir {d}: task {s.get('task')!r}, not one of {', '.join(tasks)}")
            if not isinstance(s.get("episodes"), list):
                p.error(f"--eval-dir {d}: summary.json has no 'episodes' list (not a warpmb.evaluate summary?)")
            n = len(s["episodes"])
            if missing := _missing(d, n):
                p.error(f"--eval-dir {d}: {n} episodes in summary.json, episode_<i>.npz missing for i = "
                        f"{', '.join(map(str, missing))} (evaluated without storing episodes?)")
            sources.append((f"| {d} | {s.get('seed', '-')} |", d, n))
    else:
        lead = ("experiment",) + (("task",) if task_cell else ()) + ("setting", "seed")
        store, skipped = Store(a.store), []
        known = store.experiments()
        unknown = [e for e in a.experiments if e not in known]
        if unknown:
            p.error(f"experiment(s) {', '.join(unknown)} not in {a.store}; it has: {', '.join(known) or 'none'}")
        for e in a.experiments or known:
            for r in store.records(e):
                if r.get("task") in tasks and r.get("final") and r.get("eval_dir"):
                    d, n = Path(r["eval_dir"]), len(r["episode_rewards"])
                    if missing := _missing(d, n):  # e.g. a store made on another machine
                        skipped.append(f"{r['experiment']}/{r['job_id']}: {d} lacks episode(s) "
                                       f"{', '.join(map(str, missing))} of {n}")
                        continue
                    task = f" {r['task']} |" if task_cell else ""
                    sources.append((f"| {r['experiment']} |{task} {r['setting']} | {r['seed']} |", d, n))
        for line in skipped:
            print(f"skipped {line}", file=sys.stderr)
        if not sources:
            p.error(f"no final {' / '.join(tasks)} records with stored evaluation episodes in {a.store}"
                    + (f" ({len(skipped)} skipped, above)" if skipped else ""))
    print("| " + " | ".join(lead) + " | episode " + header)
    print("|" + "---|" * (len(lead) + header.count("|")))
    for cells, d, n in sources:
        eps = stored_episodes(d)
        for i in range(n):
            print(f"{cells} {i} {row(eps[i])}")
    return 0
