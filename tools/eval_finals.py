"""Full-episode evaluations of an ablation run's final models, started as soon as each one exists.

    python tools/eval_finals.py STORE RUNS_DIR --data-root DIR [--seeds 0] [--models det stoch]
        [--episodes 5] [--max-steps K] [--concurrency 4] [--wait-pid PID]

Polls STORE's records (python -m warpmb.ablate --out STORE) for final, finished learned-model jobs
whose seed and model are asked for, links each final checkpoint to RUNS_DIR/models/<task>-<model>-s<seed>.pt
and runs ``python -m warpmb.evaluate`` on it (full episodes, seed 0, the data root's test split for
the MSE) into RUNS_DIR/eval/<task>-<model>-s<seed>, at most CONCURRENCY at a time, in the order
seeds, models, tasks. Stops once the ablation (``--wait-pid``) has exited and every found model has
been evaluated. tools/summarize_runs.py RUNS_DIR then tabulates them. Every evaluation resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def finals(store: Path, seeds: list[int], models: list[str]) -> list[dict]:
    out = []
    for p in sorted((store / "records").glob("**/*.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if r.get("final") and r.get("status") == "ok" and r.get("model") in models and r.get("seed") in seeds \
                and r.get("model_path") and r.get("train_task") == r.get("task"):
            out.append(r)
    key = lambda r: (seeds.index(r["seed"]), models.index(r["model"]), r["task"])  # noqa: E731
    return sorted(out, key=key)


def alive(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("store", type=Path)
    p.add_argument("runs", type=Path)
    p.add_argument("--data-root", type=Path, required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--models", nargs="+", default=["det", "stoch"])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default: full)")
    p.add_argument("--concurrency", type=int, default=4)
    p.add_argument("--backend", default="warp-graph")
    p.add_argument("--device", default="cuda")
    p.add_argument("--wait-pid", type=int, default=None, help="keep polling while this process runs")
    args = p.parse_args(argv)
    for sub in ("models", "eval", "logs"):
        (args.runs / sub).mkdir(parents=True, exist_ok=True)
    started: dict[str, subprocess.Popen] = {}
    while True:
        for r in finals(args.store, args.seeds, args.models):
            name = f"{r['task']}-{r['model']}-s{r['seed']}"
            if name in started:
                continue
            if sum(pr.poll() is None for pr in started.values()) >= args.concurrency:
                break
            link = args.runs / "models" / f"{name}.pt"
            if link.is_symlink() or link.exists():  # (a dangling link of an earlier store too)
                link.unlink()
            link.symlink_to(Path(r["model_path"]).resolve())
            cmd = [sys.executable, "-m", "warpmb.evaluate", "--task", r["task"], "--model", str(link),
                   "--backend", args.backend, "--data", str(args.data_root / r["task"]), "--episodes",
                   str(args.episodes), "--device", args.device, "--seed", "0", "--out", str(args.runs / "eval" / name),
                   "--no-progress"] + ([] if args.max_steps is None else ["--max-steps", str(args.max_steps)])
            log = open(args.runs / "logs" / f"eval-{name}.log", "w")
            started[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            print(f"eval_finals: started {name}", flush=True)
        running = [n for n, pr in started.items() if pr.poll() is None]
        if not running and not alive(args.wait_pid) and all(
                f"{r['task']}-{r['model']}-s{r['seed']}" in started for r in finals(args.store, args.seeds, args.models)):
            break
        time.sleep(10)
    failed = [n for n, pr in started.items() if pr.returncode != 0]
    for n in failed:
        print(f"eval_finals: FAILED: {n} (see {args.runs}/logs/eval-{n}.log)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
