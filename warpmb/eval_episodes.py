"""An evaluation folder's episodes (``python -m warpmb.evaluate --out DIR``): the episode record, its file
``DIR/episode_<i>.npz``, the batches that make the episodes, and the folder's identity.

Episodes run in fixed batches of ``--envs`` (``batches``); each file keeps the settings hash, its batch
and the batch's run, so a resumed folder is one uninterrupted run's. A damaged file is set aside and its
batch run again; a folder made by another run (``old_identity``) is refused unless --overwrite clears it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import storage

@dataclass
class Episode:
    """One finished episode. Arrays: actions (K, act_dim), observations (K + 1, obs_dim), rewards (K,)."""

    index: int
    qpos0: np.ndarray
    qvel0: np.ndarray
    actions: np.ndarray
    observations: np.ndarray
    rewards: np.ndarray
    dmc_rewards: np.ndarray
    control_dt: float
    reward_discrepancy: np.ndarray
    """(n_plans,) predicted minus observed reward of each plan's first planned step (see run_batch)."""
    n_diverged: int = 0
    """Predicted sequences with a non-finite return (counted, never replaced)."""
    horizon_reward_discrepancy: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    """(n_plans,) the chosen plan's predicted mean per-step reward over its horizon minus the mean reward
    then observed over the same span (see horizon_reward_discrepancy)."""
    torso_height: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    """(K,) torso height [m] after each control step (walker, humanoid; empty for the other domains)."""

    @property
    def normalized_reward(self) -> float:
        """Sum of per-step rewards scaled so that an episode's maximum is 1000."""
        return float(1000.0 * self.rewards.sum() / len(self.rewards))

    @property
    def dmc_return(self) -> float:
        """dm_control's own task return (its reward read at its control step)."""
        return float(self.dmc_rewards.sum())


def episode_path(out: Path, i: int) -> Path:
    return out / f"episode_{i}.npz"


def batches(episodes: int, n_envs: int) -> list[list[int]]:
    """The batches of a run: episodes 0 .. episodes-1 in consecutive groups of ``n_envs``. Fixed by the two
    numbers alone, so an episode is the same whether it ran in one go or was resumed (the agent's random
    stream is seeded per batch, its first index)."""
    return [list(range(s, min(s + n_envs, episodes))) for s in range(0, episodes, n_envs)]


@dataclass
class StoredEpisode:
    """An episode file's contents: the episode, the batch it ran in, that batch's seconds and its run."""

    episode: Episode
    settings_hash: str
    batch: list[int] | None
    """None in files written before batches were recorded."""
    wall_s: float
    run_id: str | None
    n_envs: int | None = None
    """The run's --envs (None in older files)."""


def read_episode(path: Path) -> StoredEpisode:
    with np.load(path) as z:
        ep = Episode(int(z["index"]), z["qpos0"], z["qvel0"], z["actions"], z["observations"],
                     z["rewards"], z["dmc_rewards"], float(z["control_dt"]), z["reward_discrepancy"],
                     int(z["n_diverged"]), z["horizon_reward_discrepancy"],
                     z["torso_height"] if "torso_height" in z.files else np.zeros(0))
        return StoredEpisode(ep, str(z["settings_hash"]),
                             [int(i) for i in z["batch"]] if "batch" in z.files else None,
                             float(z["wall_s"]) if "wall_s" in z.files else 0.0,
                             str(z["run_id"]) if "run_id" in z.files else None,
                             int(z["n_envs"]) if "n_envs" in z.files else None)


def load_episode(path: Path, expect_hash: str, batch: list[int] | None = None) -> StoredEpisode | None:
    """A finished episode written by a run with the same settings (and, where the file records it, in the
    same ``batch``), else None. A damaged file is moved aside (storage.set_aside): it is run again."""
    st = storage.read_or_set_aside(path, read_episode)
    if st is None or st.settings_hash != expect_hash:
        return None
    if batch is not None and st.batch is not None and st.batch != batch:
        return None  # ran beside other episodes (another --episodes): its random stream differs
    return st


def episode_files(out: Path) -> list[Path]:
    return sorted(out.glob("episode_*.npz"))


def old_identity(out: Path, settings: dict, h: str) -> dict | None:
    """The identity of the episodes already in ``out`` (None: there are none). Folders written before
    identities were recorded are judged by their summary.json (its settings and n_envs), else by an
    episode file's settings hash, with the batch size unknown."""
    recorded = storage.read_identity(out)
    if recorded is not None:
        return recorded
    files = episode_files(out)
    if not files:
        return None
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if isinstance(summary, dict) and "settings_hash" in summary:
        envs = summary.get("n_envs", "(not recorded)")
        if summary["settings_hash"] == h:
            return dict(settings, envs=envs)
        keys = set(settings) | {"precision", "gaussian_mean", "true_prefix", "true_backend", "trained_task",
                                "checkpoint_sha"}
        old = {k: summary[k] for k in keys if k in summary and not (k == "true_prefix" and not summary[k])}
        if not storage.identity_differences(old, settings):
            old["settings_hash"] = summary["settings_hash"]
        return dict(old, envs=envs)
    for f in files:
        st = storage.read_or_set_aside(f, read_episode)
        if st is not None:
            if st.settings_hash != h:
                return dict(settings_hash=st.settings_hash)
            return dict(settings, envs="(not recorded)" if st.n_envs is None else st.n_envs)
    return None


def clear_folder(out: Path) -> None:
    """Removes a folder's episodes, summary and identity (--overwrite)."""
    for f in [*episode_files(out), out / "summary.json", out / storage.IDENTITY_FILE]:
        f.unlink(missing_ok=True)
