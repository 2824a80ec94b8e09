"""Which finger-spin episodes of an ablation store got trapped at the joint limits.

    python tools/finger_trap.py STORE [EXPERIMENT ...]
    python tools/finger_trap.py --eval-dir DIR [DIR ...]

For every finger-spin record (final checkpoint) of the experiments (default: all), reads its
evaluation's stored episodes (or those of `python -m warpmb.evaluate --out DIR` folders: their
summary.json and episode_*.npz) and prints, per episode: the normalized reward, the fraction of steps
with a finger joint (proximal or distal) beyond LIMIT rad at either end of its range (+-1.92 rad), the
longest run of consecutive such steps and the joint(s) held at the limit over it, and the normalized
reward and the fraction of steps at a limit over the last TAIL steps, and the fraction of steps with
either touch sensor on (the finger touching the spinner; 0 in an episode trapped from its start, and
in one that hovers just off the limit from its start, which the rule below misses: stoch-multistep
H = 5). An episode counts as trapped when the tail earns nothing and the finger is at a limit for a
run of at least TRAPPED steps or for at least TAIL_AT of the tail (a finger that leaves the limit for a step now and then breaks every run): the
finger held against its limits, motionless, while the plans predict reward that never comes
(docs/finger-spin_cpu_2026-12-18.md: the det ensembles with the proximal joint at its upper limit;
the input-noise / --gaussian-mean runs: the stochastic ones at its lower limit; beta-NLL beta = 1
seed 2: the distal joint at its lower limit).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from warpmb.results import Store
from warpmb.tasks import get_task

LIMIT = 1.9
"""|Joint angle| [rad] counted as at a limit (both finger joints' range is +-110 degrees, 1.92 rad)."""
JOINTS = ("proximal", "distal")
"""Observations 0 and 1 (dm_control's ``position``: the two joint angles, then the tip position)."""
TOUCH = get_task("finger-spin").obs_slice("touch")
"""The task's two ``touch`` observations (dm_control's log1p of the contact force; > 0 on contact)."""
TAIL = 250
TRAPPED = 300
TAIL_AT = 0.9


def episode_stats(path: Path) -> dict:
    """Trap statistics of one stored episode (observations (T+1, 9), rewards (T,)); ``joint`` names the
    joint at a limit over more of the longest run (the first longest), 'both' where both are there over
    most of it or equally long, '-' without a run."""
    z = np.load(path)
    obs = z["observations"][:-1]  # (T, 9): the states the T actions were taken in
    per_joint = np.abs(obs[:, :len(JOINTS)]) > LIMIT  # (T, 2)
    at = per_joint.any(axis=1)
    longest = run = end = 0
    for i, v in enumerate(at):
        run = run + 1 if v else 0
        if run > longest:
            longest, end = run, i + 1
    joint = "-"
    if longest:
        share = per_joint[end - longest:end].mean(axis=0)  # (2,) of the longest run
        joint = "both" if (share > 0.5).all() or share[0] == share[1] else JOINTS[int(np.argmax(share))]
    r = z["rewards"]
    tail, tail_at = float(1000 * r[-TAIL:].mean()), float(at[-TAIL:].mean())
    touching = float((obs[:, TOUCH] > 0).any(axis=1).mean())
    trapped = tail < 1.0 and (longest >= TRAPPED or tail_at >= TAIL_AT)
    return dict(normalized=float(1000 * r.mean()), at_limit=float(at.mean()), longest=longest, joint=joint,
                tail=tail, tail_at_limit=tail_at, touching=touching, trapped=bool(trapped))


STATS_HEADER = ("| episode | normalized | at limit | longest run | joint | last 250 | last 250 at limit "
                "| touching | trapped |")


def _rows(cells: str, eval_dir: Path, n_episodes: int) -> list[str]:
    """Table rows of the first ``n_episodes`` stored episodes of ``eval_dir``, each led by ``cells``."""
    eps = sorted(eval_dir.glob("episode_*.npz"), key=lambda q: int(q.stem.split("_")[1]))
    out = []
    for q in eps[:n_episodes]:
        s = episode_stats(q)
        out.append(f"{cells} {q.stem.split('_')[1]} | {s['normalized']:.1f} | {s['at_limit']:.2f} | {s['longest']} "
                   f"| {s['joint']} | {s['tail']:.0f} | {s['tail_at_limit']:.2f} | {s['touching']:.2f} "
                   f"| {'yes' if s['trapped'] else 'no'} |")
    return out


def _table(lead: tuple[str, ...], rows: list[str]) -> None:
    n = len(lead) + STATS_HEADER.count("|") - 1
    print("| " + " | ".join(lead) + " " + STATS_HEADER)
    print("|" + "---|" * n)
    print("\n".join(rows))


def _eval_dir_rows(p: argparse.ArgumentParser, dirs: list[Path]) -> list[str]:
    rows = []
    for d in dirs:
        f = d / "summary.json"
        if not f.is_file():
            p.error(f"--eval-dir {d}: no summary.json (expected a `python -m warpmb.evaluate --out` folder)")
        summary = json.loads(f.read_text())
        if summary.get("task") != "finger-spin":
            p.error(f"--eval-dir {d}: task {summary.get('task')!r}, not 'finger-spin'")
        n = len(summary["episodes"])
        if len(list(d.glob("episode_*.npz"))) < n:
            p.error(f"--eval-dir {d}: {n} episodes in summary.json, fewer episode_*.npz files "
                    "(evaluated without storing episodes?)")
        rows += _rows(f"| {d} | {summary.get('seed', '-')} |", d, n)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store", type=Path, nargs="?", help="an ablation store (python -m warpmb.ablate --out)")
    p.add_argument("experiments", nargs="*", help="the store's experiments to read (default: all)")
    p.add_argument("--eval-dir", type=Path, nargs="+", default=[], metavar="DIR",
                   help="evaluation folders (python -m warpmb.evaluate --out) instead of a store")
    a = p.parse_args(argv)
    if a.eval_dir:
        if a.store is not None:
            p.error(f"give a store or --eval-dir, not both (got store {a.store} and --eval-dir)")
        _table(("evaluation", "seed"), _eval_dir_rows(p, a.eval_dir))
        return 0
    if a.store is None:
        p.error("give a store (STORE [EXPERIMENT ...]) or --eval-dir DIR [DIR ...]")
    store = Store(a.store)
    known = store.experiments()
    unknown = [e for e in a.experiments if e not in known]
    if unknown:
        p.error(f"experiment(s) {', '.join(unknown)} not in {a.store}; it has: {', '.join(known) or 'none'}")
    recs = [r for e in (a.experiments or known) for r in store.records(e)
            if r.get("task") == "finger-spin" and r.get("final") and r.get("eval_dir")]
    if not recs:
        p.error(f"no final finger-spin records with evaluations in {a.store}")
    rows = []
    for r in recs:
        rows += _rows(f"| {r['experiment']} | {r['setting']} | {r['seed']} |", Path(r["eval_dir"]),
                      len(r["episode_rewards"]))
    _table(("experiment", "setting", "seed"), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
