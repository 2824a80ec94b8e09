"""One job of the ablation runner: (experiment, setting, task, seed) at a scale.

A job collects its training task's dataset (or reuses one: shared between jobs, cached in the store
or given with ``--data-root``), trains the model with snapshots every ``scale.snapshot_every``
updates (shared between jobs whose training is the same, e.g. the replan intervals of one model),
evaluates each snapshot with the planner in the real simulator (``warpmb.evaluate.evaluate``, in
process) and writes one record per snapshot into the store (``warpmb.results``). Shared pieces are
built under a file lock, so concurrent jobs (a process pool, Ray tasks on a shared filesystem) build
each once; every piece resumes after a kill (collection by level batch, training from its last
checkpoint, evaluation by episode), and a checkpoint whose record exists is not evaluated again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import sys
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from . import storage
from .storage import file_lock
from .backends import LEARNED_IMPLS, default_true_backend
from .checkpoints import list_snapshots, load_checkpoint
from .config import PlannerConfig, TrainConfig, default_elites, paper_planner, paper_train_config
from .data import Dataset
from .devices import device_name, resolve_device
from .evaluate import ModelChoice, evaluate
from .experiments import NETWORK_KEYS, Experiment, Scale, Setting, horizon_for_span, width_for_budget
from .results import Store, checkpoint_name
from .tasks import Task, get_task
from .train import TrainingDiverged, train

DATA_SEED = 0
"""Seed of the collected datasets: one dataset per (task, scale), whatever the job's seed (as the
paper trains every seed on the same data)."""
RESUME_EVERY = 1000
"""Updates between a job's resumable training checkpoints (fewer where its snapshot interval is
shorter): a training killed mid-way continues from the last one, not from scratch."""
HIST_EDGES = np.linspace(-1.0, 1.0, 101)
"""(101,) bin edges of a record's reward-discrepancy histogram, 0.02 wide (per-step rewards are in
[0, 1], so a finite discrepancy is in [-1, 1]); the record keeps the (100,) counts."""
METRICS = ("normalized_reward_mean", "normalized_reward_p20", "normalized_reward_p80", "dmc_return_mean",
           "reward_discrepancy_mean", "reward_discrepancy_abs_mean", "horizon_reward_discrepancy_mean", "n_diverged",
           "mse", "mse_per_dim", "mse_train", "mse_nonfinite_rollouts", "mse_lying", "mse_lying_starts")
"""What a record copies from evaluate's summary.json."""


# --------------------------------------------------------------------------------------------------
# Datasets


def dataset_name(task: str, scale: Scale, source: str = "mpc") -> str:
    """The store's folder name of a dataset (the mpc source's keeps the name it always had)."""
    return f"{task}-{scale.name}-seed{DATA_SEED}" + ("" if source == "mpc" else f"-{source}")


def scale_learner(scale: Scale, backend: str | None = None, precision: str = "fp32"):
    """The learning agent's rounds at ``scale``: its networks and updates, its planner overrides; they plan
    with the learned-model ``backend`` (None: evaluate's default) at matmul ``precision`` (neither is
    part of any hash)."""
    from .learner import LearnerConfig
    planner = dict(scale.planner)
    return LearnerConfig(updates=scale.updates, particles=planner.pop("n_particles", None), train=dict(scale.train),
                         planner=planner, backend=backend, precision=precision)


class NoDataset(ValueError):
    """--data-root holds no dataset of the task and source (find_data_root_dataset)."""


def find_data_root_dataset(root: Path, task: str, scale: Scale, levels: tuple[int, ...],
                           source: str = "mpc") -> tuple[Path, dict, dict]:
    """The dataset of ``task`` under ``--data-root`` (``ROOT/<task>`` or ``ROOT/<task>-<scale>-seed0``;
    for another source than mpc ``ROOT/<task>-<source>`` or ``ROOT/<task>-<scale>-seed0-<source>``)
    and two identities for the job hash: over ``levels`` (for settings that name the levels they train
    on, all among them) and over every level in the folder (for settings without ``levels``, which
    train on all of them; the same where the folder holds just ``levels``). NoDataset (a ValueError) when it is
    missing, ValueError when it does not fit."""
    own = task if source == "mpc" else f"{task}-{source}"
    cands = [Path(root) / own, Path(root) / dataset_name(task, scale, source)]
    path = next((c for c in cands if (c / "meta.json").is_file()), None)
    if path is None:
        raise NoDataset(f"--data-root {root}: no dataset of {task} (looked for {' and '.join(map(str, cands))} "
                         "with a meta.json)")
    meta = json.loads((path / "meta.json").read_text())
    if meta.get("task") != task:
        raise ValueError(f"--data-root: {path} holds task {meta.get('task')!r}, not {task!r}")
    if abs(float(meta.get("base_dt", -1)) - get_task(task).base_dt) > 1e-12:
        raise ValueError(f"--data-root: {path} was recorded at base_dt {meta.get('base_dt')}, {task} needs "
                         f"{get_task(task).base_dt}")
    have = sorted(int(x) for x in meta.get("level_ids", []))
    missing = [lv for lv in levels if lv not in have]
    if missing:
        raise ValueError(f"--data-root: {path} has levels {have}; the {scale.name} scale needs {list(levels)} "
                         f"(missing {missing})")
    level_meta = {lv: meta.get("levels", {}).get(str(lv), {}) for lv in have}
    from .collect import source_budget
    counts = {lv: level_meta[lv].get("n_episodes") for lv in levels}
    per_level = source_budget(source, scale.episodes_per_level, scale.max_steps or get_task(task).episode_steps)[0]
    if any(c != per_level for c in counts.values()):
        print(f"warpmb.ablate: note: {path} has {counts} episodes per level, the {scale.name} scale collects "
              f"{per_level}{f' from {source}' if source != 'mpc' else ''}; using them as they are", file=sys.stderr)
    # Each level is known by its collection hash and a digest of its episodes' returns (the hash alone
    # misses what it leaves out, e.g. the batch size, which seeds the random streams), wherever it
    # lies, so moving the folder keeps the store's jobs and models; where a level lacks either, the
    # folder's path is added (and the hashes it has are kept).
    level_ids = {lv: [m.get("settings_hash"), m.get("returns") and storage.settings_hash(dict(returns=m["returns"]))]
                 for lv, m in level_meta.items()}

    def identity(lvs) -> dict:
        ids = {lv: level_ids[lv] for lv in lvs}
        known = all(h and r for h, r in ids.values())
        return dict(levels=ids) if known else dict(source=str(path.resolve()), levels=ids)
    return path, identity(levels), identity(have)


def collected_dataset_identity(task: str, scale: Scale, source: str = "mpc") -> dict:
    """What identifies a dataset the store collects (the mpc source's identity is the one it always had)."""
    ident = dict(source="collect", task=task, levels=list(scale.levels), episodes_per_level=scale.episodes_per_level,
                 max_steps=scale.max_steps, seed=DATA_SEED)
    if source != "mpc":
        ident["data_source"] = source
    if source == "learner":
        ident["learner"] = scale_learner(scale).settings()
    return ident


def ensure_dataset(store: Store, task: str, scale: Scale, device: str, source: str = "mpc",
                   learned_backend: str | None = None, learner_precision: str = "fp32") -> float:
    """Collects the scale's dataset of ``task`` from ``source`` into the store unless it is there (the
    learner's rounds plan with ``learned_backend`` at ``learner_precision``); returns the seconds spent."""
    from .collect import collect_dataset
    path = store.root / "data" / dataset_name(task, scale, source)
    t0 = time.perf_counter()
    with file_lock(store.lock_path(f"data-{path.name}")):
        collect_dataset(get_task(task), path, levels=list(scale.levels), episodes_per_level=scale.episodes_per_level,
                        source=source, max_steps=scale.max_steps, seed=DATA_SEED, device=resolve_device(device),
                        n_envs=min(scale.episodes_per_level, 100), progress=False,
                        learner=scale_learner(scale, learned_backend, learner_precision) if source == "learner" else None)
    return time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------
# A job


@dataclass(frozen=True)
class Job:
    """One (experiment, setting, task, seed) at a scale, with where its pieces live."""

    experiment: str
    setting: Setting
    task: str
    """The task the agent plans on."""
    seed: int
    scale: Scale
    curves: bool
    """Evaluate every snapshot (True) or the final model only."""
    store: str
    """Root of the results store."""
    device: str
    """cpu, cuda or cuda:N (resolved where the job runs)."""
    data_path: str | None
    """The training task's dataset folder (None: the true model needs none)."""
    data_id: dict | None
    """What identifies that dataset (in the job hash)."""
    collect: bool
    """Collect the dataset into the store if it is not there (False: it was given with --data-root)."""
    learned_backend: str | None = None
    true_backend: str | None = None
    train_cuda_graph: bool = False
    """Replay each training update from a CUDA graph (warpmb.train's cuda_graph; an execution option,
    not part of the job hash)."""
    learner_precision: str = "fp32"
    """The matmul precision a learner dataset's rounds plan with (LearnerConfig.precision; an execution
    option, not part of the job hash)."""
    test_data: tuple[tuple[str, str], ...] = ()
    """(source, dataset folder) of every data source the experiment trains models of the training task on,
    where there are several (the data-source ablation; plan_jobs's _pooled_sources): the final model's
    multi-step MSE on their test splits pooled (``mse_pooled``), one yardstick across sources and
    commands. Not part of the job hash."""

    # ------------------------------------------------------------------ what the job is
    @property
    def train_task(self) -> str:
        return self.setting.train_task or self.task

    @property
    def job_id(self) -> str:
        return f"{self.scale.name}-{self.task}-{self.setting.slug}-seed{self.seed}{self.scale.job_suffix}"

    @property
    def learned(self) -> bool:
        return self.setting.model != "true"

    def train_config(self) -> TrainConfig | None:
        """The TrainConfig of the job's model (None for the true model). Its checkpoint_every is the
        snapshot interval, as hashed; _train checkpoints every resume_interval(scale) instead."""
        if not self.learned:
            return None
        s, sc = self.setting, self.scale
        over: dict[str, Any] = {}
        if s.network_of is not None:
            other = paper_train_config(self.train_task, s.network_of).to_dict()
            over.update({k: other[k] for k in NETWORK_KEYS})
        over.update(sc.train, updates=sc.updates, log_every=sc.log_every, checkpoint_every=sc.snapshot_every,
                    seed=self.seed)
        over.update(s.train)
        base = paper_train_config(self.train_task, s.model, **over)
        if s.flop_members is not None:
            ref = paper_train_config(self.train_task, s.model, **dict(sc.train))
            over["hidden_units"] = width_for_budget(self.train_task, s.model, base.hidden_layers, ref.hidden_units,
                                                    base.ensemble_size, s.flop_members)
        if s.same_horizon_span and "dt" in s.train:
            ref = paper_train_config(self.train_task, s.model)
            over["horizon"] = horizon_for_span(self.train_task, s.model, ref.horizon, s.train["dt"])
        return paper_train_config(self.train_task, s.model, **over)

    def planner_config(self, plan_dt: float | None = None) -> PlannerConfig:
        """The paper's planner for the task with the scale's and the setting's overrides; a learned
        model plans at its own time step ``plan_dt``."""
        cfg = paper_planner(get_task(self.task).domain)
        changes = dict(self.scale.planner, **self.setting.planner)
        if "n_particles" in changes:
            changes.setdefault("n_elites", default_elites(changes["n_particles"], cfg.n_elites))
        if plan_dt is not None:
            changes["plan_dt"] = plan_dt
        return cfg.replace(**changes)

    def settings(self) -> dict:
        """Everything that decides the job's results (hashed into job_hash); devices and backends are
        recorded beside it, not hashed."""
        tc = self.train_config()
        sc = self.scale
        return dict(task=self.task, train_task=self.train_task, model=self.setting.model, seed=self.seed,
                    train=None if tc is None else tc.to_dict(),
                    planner=self.planner_config(None if tc is None else tc.dt).settings(),
                    evaluation=self.evaluation(),
                    snapshot_every=sc.snapshot_every if self.learned else None, dataset=self.data_id)

    def evaluation(self) -> dict:
        """How each snapshot is evaluated: episodes, their length and, other than fp32, the planning
        precision, and whether a Gaussian ensemble plans on its mean (each left out at its default, so
        earlier jobs keep their hashes)."""
        sc = self.scale
        out = dict(episodes=sc.eval_episodes, max_steps=sc.eval_max_steps)
        if self.setting.precision != "fp32":
            out["precision"] = self.setting.precision
        if self.setting.gaussian_mean:
            out["gaussian_mean"] = True
        return out

    @property
    def job_hash(self) -> str:
        return storage.settings_hash(self.settings())

    def checkpoints(self) -> list[int | None]:
        """Update counts of the snapshots the job evaluates (``[None]``: the true model)."""
        if not self.learned:
            return [None]
        sc = self.scale
        return list(range(sc.snapshot_every, sc.updates + 1, sc.snapshot_every)) if self.curves else [sc.updates]

    @property
    def final_checkpoint(self) -> str:
        return checkpoint_name(self.checkpoints()[-1])

    def model_path(self) -> Path:
        """The checkpoint of the job's model in the store (shared by jobs with the same training)."""
        tc = self.train_config()
        h = storage.settings_hash(dict(train=tc.to_dict(), dataset=self.data_id, snapshot_every=self.scale.snapshot_every))
        return Path(self.store) / "models" / f"{self.train_task}-{self.setting.model}-{h}" / "model.pt"

    def eval_dir(self, checkpoint: str) -> Path:
        s = self.settings()
        key = dict(task=s["task"], seed=s["seed"], planner=s["planner"], evaluation=s["evaluation"],
                   model=None if not self.learned else self.model_path().parent.name)
        return Path(self.store) / "evals" / f"{self.task}-{storage.settings_hash(key)}" / checkpoint

    def done(self) -> bool:
        return Store(self.store).has(self.experiment, self.job_id, self.final_checkpoint, self.job_hash)


def plan_jobs(experiment: Experiment, tasks: tuple[str, ...], seeds: int, scale: Scale, store: Path, device: str,
              data_root: Path | None = None, learned_backend: str | None = None,
              true_backend: str | None = None, train_cuda_graph: bool = False,
              learner_precision: str = "fp32", settings: list[str] | None = None) -> list[Job]:
    """The jobs of ``experiment`` over ``tasks`` x seeds 0 .. seeds-1 at ``scale``, in run order; of the
    setting labels ``settings`` only, if given.

    Settings that train on levels the scale does not collect are left out. Raises ValueError when a
    dataset under ``data_root`` is missing or does not fit, or a label is not a setting (before any
    job starts).
    """
    pairs = [(s, t) for s, t in experiment.grid(tasks)
             if set(s.train.get("levels", ())) <= set(scale.levels)]
    every_pair = pairs
    if settings:
        labels = list(dict.fromkeys(s.label for s, _ in pairs))
        unknown = [x for x in settings if x not in labels]
        if unknown:
            raise ValueError(f"--settings {unknown[0]!r} is not a setting of {experiment.name} for these tasks; "
                             f"allowed: {', '.join(labels)}")
        pairs = [(s, t) for s, t in pairs if s.label in settings]
    # (task, source) -> (path, identity over the scale's levels, over the folder's)
    data: dict[tuple[str, str], tuple[str, dict, dict]] = {}
    for s, t in pairs:
        key = (s.train_task or t, s.data_source)
        if s.model == "true" or key in data:
            continue
        if data_root is not None:
            path, ident, folder_ident = find_data_root_dataset(data_root, key[0], scale, scale.levels, key[1])
            data[key] = (str(path), ident, folder_ident)
        else:
            ident = collected_dataset_identity(key[0], scale, key[1])
            data[key] = (str(Path(store) / "data" / dataset_name(key[0], scale, key[1])), ident, ident)
    sources = _pooled_sources(every_pair, data, scale, store, data_root)
    jobs = []
    for seed in range(seeds):
        for s, t in pairs:
            path, ident, pooled = None, None, ()
            if s.model != "true":
                path, ident, folder_ident = data[(s.train_task or t, s.data_source)]
                ident = ident if s.train.get("levels") is not None else folder_ident
                pooled = sources[s.train_task or t] if len(sources[s.train_task or t]) > 1 else ()
            jobs.append(Job(experiment.name, s, t, seed, scale, experiment.curves, str(store), device, path, ident,
                            data_root is None, learned_backend, true_backend, train_cuda_graph, learner_precision,
                            pooled))
    for j in jobs:
        j.train_config()  # a setting that does not fit the task fails here, before any job starts
    return jobs


def _pooled_sources(pairs, data: dict, scale: Scale, store: Path, data_root: Path | None
                    ) -> dict[str, tuple[tuple[str, str], ...]]:
    """Training task -> (source, dataset folder) of every data source the experiment trains that task on,
    in the experiment's order: the test splits a model's pooled MSE covers (Job.test_data). Every source
    of the experiment, not only those of the --settings picked, so that the commands of one study share
    one yardstick; a store's missing ones are collected when the MSE needs them, under --data-root those
    not there are left out."""
    sources: dict[str, tuple[tuple[str, str], ...]] = defaultdict(tuple)
    for s, t in pairs:
        task, source = s.train_task or t, s.data_source
        if s.model == "true" or source in dict(sources[task]):
            continue
        if (task, source) in data:
            path = data[(task, source)][0]
        elif data_root is None:
            path = str(Path(store) / "data" / dataset_name(task, scale, source))
        else:
            try:
                path = str(find_data_root_dataset(data_root, task, scale, scale.levels, source)[0])
            except ValueError as e:  # left out of the pooled MSE; said where the folder is there but does not fit
                if not isinstance(e, NoDataset):
                    print(f"warpmb.ablate: note: the pooled test MSE leaves out {source}: {e}", file=sys.stderr)
                continue
        sources[task] += ((source, path),)
    return sources


def estimate(jobs: list[Job]) -> dict[str, int]:
    """What ``jobs`` cost: datasets and their env steps, distinct models and their updates, evaluation
    episodes, env steps and planning steps (counted for every job, done or not); ``models_trained``:
    those of the models whose last snapshot is already in the store (shared with another experiment);
    ``learner_models``: the learner datasets' round models (their updates are in ``updates``)."""
    out = dict(jobs=len(jobs), done=sum(j.done() for j in jobs), datasets=0, collect_env_steps=0, models=0,
               models_trained=0, updates=0, eval_episodes=0, eval_env_steps=0, planning_steps=0, learner_models=0)
    data, models = set(), set()
    for j in jobs:
        task = get_task(j.task)
        if j.learned:
            # its training data, and the other sources' its pooled test MSE collects where they are missing
            for source, path in ((j.setting.data_source, j.data_path),) + j.test_data:
                if not j.collect or path in data:
                    continue
                data.add(path)
                out["datasets"] += 1
                out["collect_env_steps"] += (j.scale.episodes_per_level * len(j.scale.levels)
                                             * (j.scale.max_steps or get_task(j.train_task).episode_steps))
                if source == "learner":  # a model per round after the first
                    out["learner_models"] += len(j.scale.levels) - 1
                    out["updates"] += (len(j.scale.levels) - 1) * j.scale.updates
            mp = j.model_path()
            if mp not in models:
                models.add(mp)
                out["models"] += 1
                out["updates"] += j.scale.updates
                out["models_trained"] += j.scale.updates in list_snapshots(mp)
        n_eps = len(j.checkpoints()) * j.scale.eval_episodes
        steps = n_eps * (j.scale.eval_max_steps or task.episode_steps)
        out["eval_episodes"] += n_eps
        out["eval_env_steps"] += steps
        cfg = j.planner_config()
        out["planning_steps"] += int(steps * task.control_dt / cfg.replan_interval + 0.5)
    return out


# --------------------------------------------------------------------------------------------------
# Running a job


def run_job(job: Job, progress: bool = False) -> dict:
    """Runs (or finishes) ``job``; what it prints goes to its log file. Returns a short summary.

    Returns:
      dict(job_id, status ('done', 'diverged' or 'skipped'), records written, wall_s).
    """
    if job.done():
        return dict(job_id=job.job_id, status="skipped", records=0, wall_s=0.0)
    t0 = time.perf_counter()
    with _job_log(job, "run"):
        status, n = _run(job, Store(job.store), t0, progress)
    return dict(job_id=job.job_id, status=status, records=n, wall_s=time.perf_counter() - t0)


def train_job(job: Job, progress: bool = False) -> dict:
    """The first part of ``job`` alone: its dataset and its trained model with every snapshot (what
    run_job then finds done and evaluates). Lets a runner train every model before the evaluations
    fill the GPU: a training's many small launches crawl beside a saturating rollout kernel.

    Returns:
      dict(job_id, status ('trained', 'diverged' or 'skipped': done, or the true model), records 0, wall_s).
    """
    if job.done() or not job.learned:
        return dict(job_id=job.job_id, status="skipped", records=0, wall_s=0.0)
    t0 = time.perf_counter()
    with _job_log(job, "train"):
        diverged = _train(job, Store(job.store), dict(collect_s=0.0), progress)
    return dict(job_id=job.job_id, status="trained" if diverged is None else "diverged", records=0,
                wall_s=time.perf_counter() - t0)


@contextlib.contextmanager
def _job_log(job: Job, what: str):
    """Sends what the job prints to its log file (appended), with a header line; tracebacks too."""
    log = Store(job.store).log_path(job.experiment, job.job_id)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        print(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {what} {job.job_id} pid {os.getpid()} on "
              f"{socket.gethostname()}", flush=True)
        try:
            yield
        except BaseException:
            traceback.print_exc()
            raise


def _train(job: Job, store: Store, timings: dict, progress: bool) -> str | None:
    """Collects (if the job does) and trains the job's model with its snapshots, under the model's
    lock (a finished model returns at once). Returns the divergence message, or None."""
    if job.collect:
        timings["collect_s"] = ensure_dataset(store, job.train_task, job.scale, job.device, job.setting.data_source,
                                              job.learned_backend, job.learner_precision)
        # the pooled MSE's other sources here, beside the trainings, not later beside the evaluations (one that
        # cannot be had is named by the pooled MSE, mse_pooled_missing)
        t_collect = time.perf_counter()
        _ensure_test_datasets(job, store, but=job.setting.data_source)
        timings["collect_s"] += time.perf_counter() - t_collect
    dataset = Dataset.load(job.data_path, task=job.train_task)
    ckpt = job.model_path()
    device = resolve_device(job.device, announce=False)
    t_train = time.perf_counter()
    diverged = None
    with file_lock(store.lock_path(f"model-{ckpt.parent.name}")):
        try:
            # checkpoint_every leaves the results alone; the hashed train config keeps the snapshot interval
            cfg = job.train_config().replace(checkpoint_every=resume_interval(job.scale))
            train(cfg, dataset, ckpt, device=device, progress=progress, dataset_path=job.data_path,
                  snapshot_every=job.scale.snapshot_every, cuda_graph=job.train_cuda_graph)
        except TrainingDiverged as e:
            diverged = str(e)
            print(f"warpmb.ablate: {e}")
    timings["train_wall_s"] = time.perf_counter() - t_train
    return diverged


def resume_interval(scale: Scale) -> int:
    """Updates between a job's training checkpoints: RESUME_EVERY rounded down to a multiple of the
    scale's log_every (at least one), at most its snapshot interval."""
    return min(scale.snapshot_every, max(scale.log_every, RESUME_EVERY // scale.log_every * scale.log_every))


def _run(job: Job, store: Store, t0: float, progress: bool) -> tuple[str, int]:
    device = resolve_device(job.device, announce=False)
    task = get_task(job.task)
    timings = dict(collect_s=0.0, train_s=0.0)
    common = dict(experiment=job.experiment, job_id=job.job_id, job_hash=job.job_hash, scale=job.scale.name,
                  task=job.task, train_task=job.train_task, setting=job.setting.label, model=job.setting.model,
                  data_source=job.setting.data_source,
                  x=job.setting.x, seed=job.seed, settings=job.settings(),
                  data_path=None if job.data_path is None else str(Path(job.data_path).resolve()), device=str(device),
                  device_name=device_name(device), host=socket.gethostname(), versions=storage.versions())
    written = 0
    data_returns: dict = {}  # the training data's level returns, read once the data are there (below)

    def record(updates: int | None, ckpt: Path | None, *, final: bool, status: str = "ok", extra=None) -> None:
        nonlocal written
        name = checkpoint_name(updates)
        if status == "ok" and store.has(job.experiment, job.job_id, name, job.job_hash):
            return
        rec = dict(common, checkpoint=name, updates=updates, final=final, status=status,
                   date=datetime.now(timezone.utc).strftime("%Y-%m-%d"), **(extra or {}))
        if status == "ok":
            info = None if ckpt is None else load_checkpoint(ckpt, "cpu")[1]
            rec.update(_evaluate_checkpoint(job, task, device, updates, ckpt, info, progress))
            rec["timings"] = dict(timings, eval_s=rec.pop("eval_s"), job_wall_s=time.perf_counter() - t0)
            if info is not None and final and job.test_data:
                t_pooled = time.perf_counter()
                rec.update(_pooled_test_mse(job, store, ckpt, device))
                rec["timings"]["pooled_mse_s"] = time.perf_counter() - t_pooled
            if info is not None:
                rec["timings"]["train_s"] = float(info["train_time_s"])
                rec["train_loss"] = info["history"][-1]["loss"] if info["history"] else None
                rec["dataset_returns"] = data_returns
        else:
            rec["timings"] = dict(timings, job_wall_s=time.perf_counter() - t0)
        rec["written_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        store.write(rec)
        written += 1

    if not job.learned:
        record(None, None, final=True)
        return "done", written

    diverged = _train(job, store, timings, progress)
    # read now, not after an evaluation of minutes: a record must not hinge on the data folder staying put
    data_returns.update(_dataset_returns(job))
    ckpt = job.model_path()
    wanted = job.checkpoints()
    snaps = _readable_snapshots(ckpt, wanted)
    if diverged is None and any(u not in snaps for u in wanted):  # damaged ones were moved aside: train again
        with file_lock(store.lock_path(f"model-{ckpt.parent.name}")):
            if any(u not in _readable_snapshots(ckpt, wanted) for u in wanted):
                print(f"warpmb.ablate: {ckpt} lacks snapshots {[u for u in wanted if u not in snaps]}; training it "
                      "again from the start", file=sys.stderr)
                ckpt.unlink(missing_ok=True)
        diverged = _train(job, store, timings, progress)
        snaps = _readable_snapshots(ckpt, wanted)
    for u in wanted:
        if u not in snaps:
            if diverged is None:
                raise RuntimeError(f"{ckpt} has no snapshot after {u} updates (snapshots: {sorted(snaps)})")
            continue
        record(u, snaps[u], final=u == wanted[-1] and diverged is None)
    if diverged is not None:
        record(wanted[-1], None, final=True, status="diverged", extra=dict(error=diverged))
        return "diverged", written
    return "done", written


def _evaluate_checkpoint(job: Job, task: Task, device, updates: int | None, ckpt: Path | None, info: dict | None,
                         progress: bool) -> dict:
    """Plans with the snapshot ``ckpt`` (None: the true model) and returns the record's metric fields."""
    name = checkpoint_name(updates)
    out = job.eval_dir(name)
    if ckpt is None:
        backend = job.true_backend or default_true_backend(device)
        cfg = job.planner_config()
    else:
        backend = job.learned_backend or default_learned_backend(device)
        cfg = job.planner_config(float(info["dt"]))
    sc = job.scale
    with file_lock(Store(job.store).lock_path(f"eval-{out.parent.name}-{name}")):
        summary = evaluate(task, cfg, episodes=sc.eval_episodes, n_envs=sc.eval_episodes, seed=job.seed,
                           max_steps=sc.eval_max_steps, device=device,
                           model=ModelChoice(backend, ckpt, None if ckpt is None else Path(job.data_path)),
                           out=out, progress=progress, transfer=job.train_task != job.task,
                           precision=job.setting.precision, gaussian_mean=job.setting.gaussian_mean,
                           overwrite=True)  # episodes of another identity (e.g. backend) are not this job's: redone
    disc = np.concatenate([np.load(p)["reward_discrepancy"] for p in sorted(out.glob("episode_*.npz"))
                           if int(p.stem.split("_")[1]) < sc.eval_episodes] or [np.zeros(0)])
    finite = disc[np.isfinite(disc)]
    counts, _ = np.histogram(np.clip(finite, HIST_EDGES[0], HIST_EDGES[-1]), HIST_EDGES)
    fields = {k: summary.get(k) for k in METRICS}
    return dict(fields, episode_rewards=[e["normalized_reward"] for e in summary["episodes"]],
                reward_discrepancy_hist=dict(edges=HIST_EDGES.tolist(), counts=counts.tolist(),
                                             n_nonfinite=int(disc.size - finite.size)),
                backend=backend, planner=dataclasses.asdict(cfg), eval_dir=str(out),
                model_path=None if ckpt is None else str(ckpt), eval_s=float(summary["wall_time_s"]))


def _pooled_test_mse(job: Job, store: Store, ckpt: Path, device) -> dict:
    """The record fields of the model ``ckpt``'s 0.5 s multi-step MSE on the test splits of every dataset in
    ``job.test_data``, normalised by their pooled variance (warpmb.metrics.pooled_multistep_mse), and for
    walker and humanoid from their lying start states; the sources' datasets are collected first where
    they are not yet (as their own jobs would; also those of settings the command did not pick).
    ``mse_pooled_sources`` names the sources planned: numbers pooled over other sets are not comparable.
    A dataset that cannot be had (e.g. a learner round diverged) is left out and named in
    ``mse_pooled_missing``; any other failure is ``mse_pooled_error``, and the job's record is kept."""
    try:
        return _pooled_test_mse_fields(job, store, ckpt, device)
    except Exception as e:  # noqa: BLE001 -- an extra metric: the evaluation before it is not lost
        return dict(mse_pooled_sources=[s for s, _ in job.test_data], mse_pooled_error=f"{type(e).__name__}: {e}")


def _pooled_test_mse_fields(job: Job, store: Store, ckpt: Path, device) -> dict:
    from .coverage import lying_start_mask
    from .metrics import pooled_multistep_mse, pooled_variance
    sets, missing = {}, _ensure_test_datasets(job, store)
    for source, path in job.test_data:
        if source in missing:
            continue
        try:
            sets[source] = Dataset.load(path, task=job.train_task)
        except (ValueError, OSError) as e:
            missing[source] = f"{type(e).__name__}: {e}"
    out: dict[str, Any] = dict(mse_pooled_sources=[s for s, _ in job.test_data])
    if missing:
        out["mse_pooled_missing"] = missing
    if len(sets) < 2:
        return dict(out, mse_pooled_error="fewer than two of the sources' datasets are there")
    tests = {source: ds.split("test") for source, ds in sets.items()}
    base_dt = next(iter(sets.values())).base_dt
    net, _ = load_checkpoint(ckpt, device)
    var = pooled_variance(tests.values())
    lying = lying_start_mask(get_task(job.train_task))
    for key, mask in [("mse_pooled", None)] + ([("mse_lying_pooled", lying)] if lying is not None else []):
        try:
            r = pooled_multistep_mse(net, tests, base_dt, 0.5, var, start_mask=mask)
        except ValueError as e:
            out[f"{key}_error"] = str(e)
            continue
        out.update({key: r.mse, f"{key}_by_source": r.by_part, f"{key}_starts": r.n_starts})
        if r.left_out:
            out[f"{key}_left_out"] = r.left_out
    return out


_UNOBTAINABLE: dict[tuple, str] = {}
"""(store, task, scale, source, learner backend and precision) -> why its dataset could not be collected, in
this process: a learner round that diverged is not trained again for every job that pools it."""


def _ensure_test_datasets(job: Job, store: Store, but: str | None = None) -> dict[str, str]:
    """Collects the datasets of the pooled MSE's sources (``job.test_data``, all ``but`` one) that the store
    lacks, where the job collects its data; returns those that cannot be had (e.g. a learner round
    diverged), source -> the error. A dataset that failed once in this process is not tried again."""
    missing = {}
    for source, _ in job.test_data if job.collect else ():
        if source == but:
            continue
        key = (str(Path(store.root).resolve()), job.train_task, job.scale.name, source, job.learned_backend,
               job.learner_precision)
        if key in _UNOBTAINABLE:
            missing[source] = _UNOBTAINABLE[key]
            continue
        try:
            ensure_dataset(store, job.train_task, job.scale, job.device, source, job.learned_backend,
                           job.learner_precision)
        except (TrainingDiverged, ValueError, OSError) as e:
            missing[source] = _UNOBTAINABLE[key] = f"{type(e).__name__}: {e}"
    return missing


def _readable_snapshots(ckpt: Path, wanted: list[int | None]) -> dict[int, Path]:
    """The snapshots of ``ckpt`` on disk, those of ``wanted`` checked readable: a damaged one is moved aside
    (storage.set_aside) and left out."""
    from .checkpoints import read_checkpoint
    snaps = list_snapshots(ckpt)
    for u in wanted:
        if u in snaps and storage.read_or_set_aside(snaps[u], read_checkpoint) is None:
            del snaps[u]
    return snaps


def default_learned_backend(device) -> str:
    """The learned-model backend evaluate uses by default: Warp on CUDA, torch on the CPU."""
    if getattr(device, "type", str(device)) != "cuda":
        return "torch"
    return "warp-graph" if "warp-graph" in LEARNED_IMPLS else "warp"


def _dataset_returns(job: Job) -> dict[str, dict]:
    """Mean and maximum normalized return of each level of the training data (for dataset-level)."""
    meta = json.loads((Path(job.data_path) / "meta.json").read_text())
    return {lv: {"mean": m.get("return_mean"), "max": m.get("return_max")} for lv, m in meta.get("levels", {}).items()}
