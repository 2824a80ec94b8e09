"""Per-episode tables over stored evaluation episodes, shared by the diagnostics finger_trap and
walker_getup: the CLI that takes an ablation store or evaluation folders, the episodes it selects, and
the markdown table.

    python -m warpmb.diagnose finger_trap STORE [EXPERIMENT ...]  |  --eval-dir DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Iterable

from ..results import Store
from ..storage import read_input


def episode_paths(eval_dir: Path, n: int) -> list[Path]:
    """The paths of episodes 0 .. n-1 of an evaluation folder (``warpmb.evaluate`` names them
    ``episode_<i>.npz``; other files there are never looked at)."""
    return [eval_dir / f"episode_{i}.npz" for i in range(n)]


def _missing(paths: list[Path]) -> list[int]:
    return [i for i, q in enumerate(paths) if not q.is_file()]


def episode_table_cli(description: str, tasks: Iterable[str], header: str,
                      row: Callable[[Path], str], argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parses ``STORE [EXPERIMENT ...]`` or ``--eval-dir DIR ...`` and prints one markdown row per
    stored episode of ``tasks``: a store's final records (led by experiment, [task,] setting, seed) or
    ``python -m warpmb.evaluate --out`` folders (led by folder, seed). ``header`` is the statistics'
    part of the header row ("| a | b |"); ``row(episode_path)`` gives that part of a row; ``prog``:
    the command's name in its usage lines."""
    tasks = tuple(tasks)
    p = argparse.ArgumentParser(prog=prog, description=description)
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
    sources: list[tuple[str, list[Path]]] = []  # (leading cells, the folder's episodes)
    if a.eval_dir:
        lead = ("evaluation", "seed")
        for d in a.eval_dir:
            f = d / "summary.json"
            if not f.is_file():
                p.error(f"--eval-dir {d}: no summary.json (expected a `python -m warpmb.evaluate --out` folder)")
            try:
                s = read_input(f, lambda q: json.loads(q.read_text()), "--eval-dir")
            except ValueError as e:
                p.error(str(e))
            if not isinstance(s, dict) or s.get("task") not in tasks:
                p.error(f"--eval-dir {d}: task {s.get('task')!r}, not one of {', '.join(tasks)}")
            if not isinstance(s.get("episodes"), list):
                p.error(f"--eval-dir {d}: summary.json has no 'episodes' list (not a warpmb.evaluate summary?)")
            eps = episode_paths(d, len(s["episodes"]))
            if missing := _missing(eps):
                p.error(f"--eval-dir {d}: {len(eps)} episodes in summary.json, episode_<i>.npz missing for i = "
                        f"{', '.join(map(str, missing))} (evaluated without storing episodes?)")
            sources.append((f"| {d} | {s.get('seed', '-')} |", eps))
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
                    eps = episode_paths(Path(r["eval_dir"]), len(r["episode_rewards"]))
                    if missing := _missing(eps):  # e.g. a store made on another machine
                        skipped.append(f"{r['experiment']}/{r['job_id']}: {r['eval_dir']} lacks episode(s) "
                                       f"{', '.join(map(str, missing))} of {len(eps)}")
                        continue
                    task = f" {r['task']} |" if task_cell else ""
                    sources.append((f"| {r['experiment']} |{task} {r['setting']} | {r['seed']} |", eps))
        for line in skipped:
            print(f"skipped {line}", file=sys.stderr)
        if not sources:
            p.error(f"no final {' / '.join(tasks)} records with stored evaluation episodes in {a.store}"
                    + (f" ({len(skipped)} skipped, above)" if skipped else ""))
    try:  # every row before the table is printed: a damaged episode file is exit code 2 naming it
        rows = [f"{cells} {i} {read_input(q, row, 'episode')}" for cells, eps in sources for i, q in enumerate(eps)]
    except ValueError as e:
        p.error(str(e))
    print("| " + " | ".join(lead) + " | episode " + header)
    print("|" + "---|" * (len(lead) + header.count("|")))
    for line in rows:
        print(line)
    return 0
