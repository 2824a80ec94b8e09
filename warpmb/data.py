"""The on-disk dataset: episodes of five competence levels per task, recorded at a fine base step.

Layout of a dataset folder::

    DIR/meta.json          task, base_dt, levels, per-level returns, collection rule, versions
    DIR/level_<k>.npz      one level's episodes (arrays below) and a copy of its metadata

Arrays of a level (N episodes of K base steps): ``obs`` (N, K + 1, D) float32, ``actions``
(N, K, A) float32 (the action applied during each base step), ``rewards`` (N, K) float32 (the task's
dense reward), ``qpos`` (N, K + 1, nq) and ``qvel`` (N, K + 1, nv) float64 (the physics state).
The train/test split is 80/20 by episode, a fixed permutation per level (``split_indices``).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import storage

FORMAT_VERSION = 1
TEST_FRACTION = 0.2
_ARRAYS = ("obs", "actions", "rewards", "qpos", "qvel")


@dataclass
class Episodes:
    """Episodes of equal length. Shapes: obs (N, K+1, D), actions (N, K, A), rewards (N, K),
    qpos (N, K+1, nq), qvel (N, K+1, nv)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray

    @property
    def n_episodes(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[1])

    def select(self, idx) -> "Episodes":
        return Episodes(*(getattr(self, k)[idx] for k in _ARRAYS))

    @staticmethod
    def concat(parts: list["Episodes"]) -> "Episodes":
        return Episodes(*(np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAYS))

    def returns(self) -> np.ndarray:
        """(N,) normalized reward of each episode (maximum 1000)."""
        return 1000.0 * self.rewards.mean(1)


@dataclass
class NormStats:
    """Normalisation statistics of a training split for a model time step (shapes (D,), (A,), (D, D))."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    delta_mean: np.ndarray
    delta_std: np.ndarray
    obs_chol: np.ndarray


def split_indices(n: int, level: int, split: str) -> np.ndarray:
    """Episode indices of ``split`` ('train', 'test' or 'all') among a level's ``n`` episodes."""
    if split not in ("train", "test", "all"):
        raise ValueError(f"split={split!r} must be 'train', 'test' or 'all'")
    if split == "all":
        return np.arange(n)
    perm = np.random.default_rng([20211, level]).permutation(n)
    n_test = max(1, int(round(TEST_FRACTION * n))) if n > 1 else 0  # every level of 2+ episodes is tested
    return np.sort(perm[:n_test] if split == "test" else perm[n_test:])


ACTION_LABEL = "mean-over-model-step"
"""How ``subsample`` labels a model step's action (part of a checkpoint's dataset fingerprint)."""

WINDOW_OFFSETS = ("all", "first")
"""Where training windows of model steps may start in data recorded at a finer base step: 'all' at every
base step, 'first' at multiples of m only (the data subsampled from offset 0)."""


def model_step_multiple(dt: float, base_dt: float) -> int:
    """m with dt = m * base_dt; ValueError naming both when dt is not a positive multiple of base_dt."""
    m = round(dt / base_dt)
    if m < 1 or abs(m * base_dt - dt) > 1e-9 * max(1.0, dt):
        k = [round(base_dt * i, 10) for i in range(1, 6)]
        raise ValueError(f"--dt {dt} s is not a multiple of the dataset's base step {base_dt} s; "
                         f"allowed: {', '.join(map(str, k))}, ... s")
    return m


def subsample(ep: Episodes, base_dt: float, dt: float) -> Episodes:
    """Every m-th observation, m = dt / base_dt, with the model step's action the mean of its m base actions.

    The data's actions change at the control rate, so a model step longer than the control step spans
    several actions; their mean is what a model that holds one action per step (as the planner does)
    should be trained on. Labelling the step with its first action alone cut the share of the velocity
    change that (obs, action) explain (ball_in_cup at 0.04 s on random C MuJoCo episodes,
    tests/test_data.py: R^2 0.87 -> 0.56).
    """
    m = model_step_multiple(dt, base_dt)
    k = (ep.n_steps // m) * m
    n = ep.n_episodes
    r = ep.rewards[:, :k].reshape(n, -1, m)[..., -1]  # reward after each model step
    a = ep.actions[:, :k].reshape(n, -1, m, ep.actions.shape[-1]).mean(2, dtype=np.float64).astype(ep.actions.dtype)
    return Episodes(ep.obs[:, :k + 1:m], a, r, ep.qpos[:, :k + 1:m], ep.qvel[:, :k + 1:m])


def sliding_mean_actions(actions: np.ndarray, m: int) -> np.ndarray:
    """The mean of the m base actions from every base step: (N, K, A) -> (N, K - m + 1, A), entry s the
    mean of actions[:, s:s + m] (the label ``subsample`` gives the model step starting at s)."""
    win = np.lib.stride_tricks.sliding_window_view(actions, m, axis=1)  # (N, K - m + 1, A, m), a view
    return win.mean(-1, dtype=np.float64).astype(actions.dtype)


@dataclass
class StepWindows:
    """Episodes laid out for training windows of model steps, each model step ``stride`` rows long.

    A window of H model steps starting at row s (0 <= s <= n_rows - 1 - H * stride) holds the
    observations obs[n, s + i * stride] for i = 0 .. H and the actions actions[n, s + i * stride] for
    i = 0 .. H - 1. Shapes: obs (N, R, D); actions (N, R - stride, A), actions[n, r] the action of the
    model step from row r to row r + stride.
    """

    obs: np.ndarray
    """(N, R, D) observation rows (the base step's for 'all', the model step's for 'first')."""
    actions: np.ndarray
    """(N, R - stride, A) the action of the model step that starts at each row."""
    stride: int
    """Rows per model step: m for 'all', 1 for 'first'."""
    offsets: str
    """'all' or 'first' (WINDOW_OFFSETS): how the windows were laid out."""

    @property
    def n_episodes(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self.obs.shape[1])

    @property
    def model_steps(self) -> int:
        """Model steps of an episode (the longest window)."""
        return (self.n_rows - 1) // self.stride

    def n_starts(self, horizon: int) -> int:
        """Start rows of a window of ``horizon`` model steps per episode (0 when none fits)."""
        return max(0, self.n_rows - horizon * self.stride)

    def window(self, episode: int, start: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """One window: observations (H + 1, D) and actions (H, A)."""
        if not 0 <= start < self.n_starts(horizon):
            raise ValueError(f"start {start} is outside [0, {self.n_starts(horizon) - 1}] for windows of "
                             f"{horizon} steps")
        rows = start + self.stride * np.arange(horizon + 1)
        return self.obs[episode, rows], self.actions[episode, rows[:-1]]

    def stats(self, dt: float) -> NormStats:
        """Normalisation statistics over every model step the windows hold: the observations, the model
        steps' actions, (x' - x) / dt over every model step, and the observations' covariance."""
        d = self.obs.shape[-1]
        obs = self.obs.reshape(-1, d).astype(np.float64)
        act = self.actions.reshape(-1, self.actions.shape[-1]).astype(np.float64)
        delta = ((self.obs[:, self.stride:] - self.obs[:, :-self.stride]) / dt).reshape(-1, d).astype(np.float64)
        cov = np.cov(obs, rowvar=False) + 1e-9 * np.eye(d)  # constant dims stay factorable
        std = lambda x: np.maximum(x.std(0), 1e-6)  # noqa: E731
        f = np.float32
        return NormStats(obs.mean(0).astype(f), std(obs).astype(f), act.mean(0).astype(f), std(act).astype(f),
                         delta.mean(0).astype(f), std(delta).astype(f), np.linalg.cholesky(cov).astype(f))


def step_windows(ep: Episodes, base_dt: float, dt: float, offsets: str = "all") -> StepWindows:
    """The training windows of model step ``dt`` over episodes recorded at ``base_dt`` (m = dt / base_dt).

    'all': the observations stay at the base step (stride m, no copy), a window may start at every base
    step s in [0, K - H m] (K base steps), and the action of a model step is the mean of its m base
    actions (``sliding_mean_actions``, the same label ``subsample`` gives); N (K - H m + 1) windows of H
    steps. 'first': the episodes subsampled from offset 0 (``subsample``, stride 1); N (floor(K / m) - H + 1)
    windows. The two are equal at m = 1.
    """
    if offsets not in WINDOW_OFFSETS:
        raise ValueError(f"offsets={offsets!r} must be one of {', '.join(WINDOW_OFFSETS)}")
    m = model_step_multiple(dt, base_dt)
    if offsets == "first":
        sub = subsample(ep, base_dt, dt)
        return StepWindows(sub.obs, sub.actions, 1, offsets)
    return StepWindows(ep.obs, sliding_mean_actions(ep.actions, m), m, offsets)


def window_label(offsets: str, m: int) -> str:
    """How a model step's windows and actions are made from the data, for a checkpoint's dataset
    fingerprint: ACTION_LABEL, with the offsets where they change the windows ('all' at m > 1)."""
    return ACTION_LABEL if offsets == "first" or m == 1 else f"{ACTION_LABEL}|windows-at-every-base-step"


@dataclass
class Dataset:
    """All levels of one task. ``levels`` maps the competence level (0..4) to its episodes."""

    task: str
    base_dt: float
    levels: dict[int, Episodes]
    meta: dict = field(default_factory=dict)

    def split(self, split: str = "train", levels: list[int] | None = None) -> Episodes:
        """The episodes of ``split`` over ``levels`` (default all), concatenated in level order."""
        levels = sorted(self.levels) if levels is None else levels
        for lv in levels:
            if lv not in self.levels:
                raise ValueError(f"level {lv} is not in this dataset; it has levels {sorted(self.levels)}")
        return Episodes.concat([self.levels[lv].select(split_indices(self.levels[lv].n_episodes, lv, split))
                                for lv in levels])

    def stats(self, dt: float, levels: list[int] | None = None, offsets: str = "all") -> NormStats:
        """Statistics of the train split at model step ``dt`` over the windows of ``offsets``
        (``step_windows``): obs, actions, (x' - x) / dt, obs covariance."""
        return step_windows(self.split("train", levels), self.base_dt, dt, offsets).stats(dt)

    # ------------------------------------------------------------------------------------- files
    def level_meta(self, level: int) -> dict:
        return dict(self.meta.get("levels", {}).get(str(level), {}), level=level)

    def save(self, path: Path) -> None:
        """Writes every level and ``meta.json`` atomically."""
        path = Path(path)
        for lv, ep in self.levels.items():
            save_level(path, self.task, self.base_dt, lv, ep, self.level_meta(lv))
        write_meta(path, self.task, self.base_dt, self.meta)

    @classmethod
    def load(cls, path: Path, task: str | None = None) -> "Dataset":
        """Reads a dataset folder; refuses a corrupt or truncated file and a dataset of another task."""
        path = Path(path)
        meta_file = path / "meta.json"
        if not meta_file.exists():
            raise ValueError(f"{path} is not a warpmb dataset: {meta_file.name} is missing")
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{meta_file} is corrupt: {e}") from e
        if meta.get("format") != FORMAT_VERSION:
            raise ValueError(f"{meta_file}: format {meta.get('format')!r}, this warpmb reads format {FORMAT_VERSION}")
        if task is not None and meta["task"] != task:
            raise ValueError(f"{path} holds task {meta['task']!r}, not {task!r}")
        levels = {}
        for lv in meta["level_ids"]:
            levels[int(lv)] = load_level(path / f"level_{lv}.npz", meta["task"], meta["base_dt"])
        return cls(meta["task"], float(meta["base_dt"]), levels, meta)


def save_level(path: Path, task: str, base_dt: float, level: int, ep: Episodes, meta: dict) -> None:
    """Writes ``DIR/level_<level>.npz`` atomically."""
    m = dict(meta, task=task, base_dt=base_dt, level=level, format=FORMAT_VERSION)
    storage.save_npz(Path(path) / f"level_{level}.npz", meta=json.dumps(m, default=str),
                     **{k: getattr(ep, k) for k in _ARRAYS})


def load_level(file: Path, task: str, base_dt: float) -> Episodes:
    """One level's episodes, checked against the dataset's task and base step."""
    try:
        with np.load(file) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in _ARRAYS}
    except FileNotFoundError as e:
        raise ValueError(f"{file} is missing from the dataset") from e
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError) as e:
        raise ValueError(f"{file} is corrupt or truncated ({type(e).__name__}: {e})") from e
    if meta.get("task") != task or abs(float(meta.get("base_dt", -1)) - base_dt) > 1e-12:
        raise ValueError(f"{file} holds task {meta.get('task')!r} at base_dt {meta.get('base_dt')}, "
                         f"the dataset is {task!r} at {base_dt}")
    ep = Episodes(**arrays)
    n, k = ep.actions.shape[:2]
    if ep.obs.shape[:2] != (n, k + 1) or ep.rewards.shape != (n, k) or ep.qpos.shape[:2] != (n, k + 1):
        raise ValueError(f"{file} has inconsistent shapes: obs {ep.obs.shape}, actions {ep.actions.shape}, "
                         f"rewards {ep.rewards.shape}, qpos {ep.qpos.shape}")
    return ep


def write_meta(path: Path, task: str, base_dt: float, meta: dict) -> None:
    """Writes ``DIR/meta.json`` listing the levels present."""
    path = Path(path)
    present = sorted(int(p.stem.split("_")[1]) for p in path.glob("level_*.npz"))
    storage.write_json(path / "meta.json", dict(meta, task=task, base_dt=base_dt, format=FORMAT_VERSION,
                                                level_ids=present))
