"""What a dataset level covers: its return spread and, per domain, the states a planner must know.

A learned model can only be trusted where its data went. For the legged domains that is above all the
ground: every walker episode starts from a random pose and falls, so a model that never saw purposeful
actions while lying predicts an imagined get-up. For finger, the spinner is only driven while the tip
touches it. ``level_coverage`` measures this on recorded episodes:

- every task: normalized return min / mean / max over the level's episodes;
- walker, humanoid: the share of recorded steps with the torso below ``LYING_HEIGHT`` (0.8 m) and the
  number of get-ups (the torso from below ``LYING_HEIGHT`` to above ``STANDING_HEIGHT``, 1.1 m, staying
  there for ``HOLD_S``, 0.5 s) and falls (from such a stand back below ``LYING_HEIGHT``);
- finger: the share of steps with either fingertip touch sensor on (the tip on the spinner).

``flat_levels`` flags levels whose mean returns lie within 5% of each other: competence levels that do
not spread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .tasks import Task

LYING_HEIGHT = 0.8
"""[m] torso height below which a walker or humanoid counts as lying (or falling) on the ground."""
STANDING_HEIGHT = 1.1
"""[m] torso height above which it counts as up (walker stands at 1.2 m, dm_control's stand height)."""
HOLD_S = 0.5
"""[s] a get-up counts once the torso stays above STANDING_HEIGHT this long."""
FLAT_TOLERANCE = 0.05
"""Two levels whose mean returns differ by less than this fraction of the larger are flagged as flat."""

LEGGED_DOMAINS = ("walker", "humanoid")


def torso_height(domain: str, obs: np.ndarray, qpos: np.ndarray, height_slice: slice | None = None) -> np.ndarray:
    """Torso height [m] per recorded step: walker's ``height`` observation, the humanoid's root z.

    Args:
      obs: (..., D) observations; qpos: (..., nq) positions; height_slice: walker's ``height`` field.

    Returns:
      (...) heights.
    """
    if domain == "walker":
        return obs[..., height_slice][..., 0]
    if domain == "humanoid":
        return qpos[..., 2]  # the free joint's z is the torso's
    raise ValueError(f"no torso height for domain {domain!r}; known: {', '.join(LEGGED_DOMAINS)}")


@dataclass(frozen=True)
class Transition:
    """A get-up (the torso up from the ground) or a fall, at record index ``step``."""

    kind: str
    """'getup' or 'fall'."""
    step: int


def transitions(height: np.ndarray, dt: float) -> list[Transition]:
    """Get-ups and falls of one episode's torso heights (K,) recorded every ``dt`` seconds.

    A get-up is counted at the first step above STANDING_HEIGHT of a stay there of at least HOLD_S that
    follows a step below LYING_HEIGHT; a fall at the first step below LYING_HEIGHT after a counted
    get-up, or after a stand the episode started in (it starts up: above STANDING_HEIGHT for HOLD_S).
    """
    hold = max(1, int(round(HOLD_S / dt)))
    up = _held_up(height, hold)
    out: list[Transition] = []
    state = "between"  # neither counted as down nor as up yet
    for k in range(len(height)):
        if up[k] and state != "up":
            if state == "down":
                out.append(Transition("getup", k))
            state = "up"  # (from "between": a stand the episode started in, or a stumble above 0.8 m)
        elif height[k] < LYING_HEIGHT and not up[k]:
            if state == "up":
                out.append(Transition("fall", k))
            state = "down"
    return out


def _held_up(height: np.ndarray, hold: int) -> np.ndarray:
    """(K,) True at step k when heights k .. k + hold - 1 are all above STANDING_HEIGHT (the episode's end
    counts as held when every remaining step is)."""
    above = height > STANDING_HEIGHT
    k = len(height)
    # run length of consecutive True from each index forward
    run = np.zeros(k + 1, dtype=np.int64)
    for i in range(k - 1, -1, -1):
        run[i] = run[i + 1] + 1 if above[i] else 0
    idx = np.arange(k)
    return (run[:k] >= hold) | (above & (run[:k] == k - idx))


def level_coverage(task, obs: np.ndarray, qpos: np.ndarray, rewards: np.ndarray, dt: float) -> dict:
    """Coverage statistics of one level.

    Args:
      task: a warpmb.tasks.Task.
      obs: (N, K + 1, D) observations, qpos (N, K + 1, nq), rewards (N, K), recorded every ``dt`` s.

    Returns:
      dict with return_min / return_mean / return_max (normalized, 1000 max) and, per domain,
      lying_share, getups, falls (walker, humanoid) or contact_share (finger).
    """
    returns = 1000.0 * rewards.mean(1)
    out = dict(return_min=float(returns.min()), return_mean=float(returns.mean()),
               return_max=float(returns.max()))
    if task.domain in LEGGED_DOMAINS:
        sl = task.obs_slice("height") if task.domain == "walker" else None
        h = torso_height(task.domain, obs[:, 1:], qpos[:, 1:], sl)  # the states after each step
        events = [transitions(h[i], dt) for i in range(h.shape[0])]
        out.update(lying_share=float((h < LYING_HEIGHT).mean()),
                   getups=sum(e.kind == "getup" for ev in events for e in ev),
                   falls=sum(e.kind == "fall" for ev in events for e in ev))
    elif task.domain == "finger":
        touch = obs[:, 1:, task.obs_slice("touch")]
        out.update(contact_share=float((touch > 0).any(-1).mean()))
    return out


COVERAGE_FIELDS = ("return_min", "return_mean", "return_max", "lying_share", "getups", "falls", "contact_share")
"""Every field level_coverage may report (a level's meta.json holds those of its domain)."""


def flat_levels(means: dict[int, float], tolerance: float = FLAT_TOLERANCE) -> list[tuple[int, int]]:
    """Pairs of levels (a, b), a < b, whose mean returns differ by less than ``tolerance`` of the larger
    magnitude (levels that do not spread)."""
    lv = sorted(means)
    out = []
    for i, a in enumerate(lv):
        for b in lv[i + 1:]:
            big = max(abs(means[a]), abs(means[b]))
            if big > 0 and abs(means[a] - means[b]) < tolerance * big:
                out.append((a, b))
    return out


def lying_start_mask(task: Task):
    """For walker and humanoid, a start_mask (warpmb.metrics.multistep_mse_detail) keeping the start states
    with the torso below 0.8 m (lying or falling: where data from near-expert agents is thin); None for
    the other domains."""
    if task.domain not in LEGGED_DOMAINS:
        return None
    sl = task.obs_slice("height") if task.domain == "walker" else None
    return lambda ep: torso_height(task.domain, ep.obs, ep.qpos, sl) < LYING_HEIGHT
