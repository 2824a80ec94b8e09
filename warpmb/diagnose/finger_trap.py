"""Which finger-spin episodes of an ablation store got trapped at the joint limits.

    python -m warpmb.diagnose finger_trap STORE [EXPERIMENT ...]
    python -m warpmb.diagnose finger_trap --eval-dir DIR [DIR ...]

For every finger-spin record (final checkpoint) of the experiments (default: all), reads its
evaluation's stored episodes (or those of `python -m warpmb.evaluate --out DIR` folders: their
summary.json and episode_*.npz) and prints, per episode: the normalized reward, the fraction of steps
with a finger joint (proximal or distal) beyond LIMIT rad at either end of its range (+-1.92 rad), the
longest run of consecutive such steps and the joint(s) held at the limit over it, and the normalized
reward and the fraction of steps at a limit over the last TAIL steps, and the fraction of steps with
either touch sensor on (the finger touching the spinner; 0 in an episode trapped from its start, and in
one that hovers just off the limit from its start, which the trapped rule misses: stoch-multistep H =
5). An episode is idle when its tail earns nothing and neither touch sensor is on over the tail, at the
limit or not (the hovering finger is idle, not trapped). An episode counts as trapped when the tail
earns nothing and the finger is at a limit for a run of at least TRAPPED steps or for at least TAIL_AT
of the tail (a finger that leaves the limit for a step now and then breaks every run): the finger held
against its limits, motionless, while the plans predict reward that never comes
(docs/finger-spin_cpu_2026-12-18.md: the det ensembles with the proximal joint at its upper limit; the
input-noise / --gaussian-mean runs: the stochastic ones at its lower limit; beta-NLL beta = 1 seed 2:
the distal joint at its lower limit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..tasks import get_task
from . import prog
from .episode_tables import episode_table_cli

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
    touch = (obs[:, TOUCH] > 0).any(axis=1)  # (T,)
    trapped = tail < 1.0 and (longest >= TRAPPED or tail_at >= TAIL_AT)
    idle = tail < 1.0 and not touch[-TAIL:].any()
    return dict(normalized=float(1000 * r.mean()), at_limit=float(at.mean()), longest=longest, joint=joint,
                tail=tail, tail_at_limit=tail_at, touching=float(touch.mean()), trapped=bool(trapped),
                idle=bool(idle))


HEADER = ("| normalized | at limit | longest run | joint | last 250 | last 250 at limit | touching "
          "| trapped | idle |")


def row(path: Path) -> str:
    """The statistics' cells of one episode's table row."""
    s = episode_stats(path)
    return (f"| {s['normalized']:.1f} | {s['at_limit']:.2f} | {s['longest']} | {s['joint']} | {s['tail']:.0f} "
            f"| {s['tail_at_limit']:.2f} | {s['touching']:.2f} | {'yes' if s['trapped'] else 'no'} "
            f"| {'yes' if s['idle'] else 'no'} |")


def main(argv: list[str] | None = None) -> int:
    return episode_table_cli(__doc__.splitlines()[0], ("finger-spin",), HEADER, row, argv, prog=prog("finger_trap"))


if __name__ == "__main__":
    raise SystemExit(main())
