"""A learning agent as the data source: model-based data aggregation, one competence level per round.

The paper's datasets are five snapshots of a learning agent (MPO): "diverse trajectories including
random movements and optimal trajectories". This is warpmb's own learning agent, built from its own
parts:

    round 0: smooth random actions (the CEM planner's colored-noise samples around a zero mean)
    round k: an ensemble (the paper's network and loss for the task) trained on rounds 0 .. k-1,
             then the CEM-MPC agent planning on it collects round k (optionally with Gaussian
             exploration noise on the executed actions)

Round k is level k of the dataset. Early rounds plan on models that know little: they thrash about on
the ground, fall and try to get up, which is where a near-expert MPC agent's data is thin; later rounds
approach the converged agent. Each round's model is kept under ``DIR/learner/round_<k>-<hash>/model.pt``
and named in the level's metadata with the hash of its training settings. A level's settings hash
covers the learner's settings and the hashes of every earlier round, so changing round 1 collects
rounds 2 .. 4 again; a killed run resumes at the round (and the batch, and the training update) where
it stopped.
"""

from __future__ import annotations

import math
import shutil
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from . import storage
from .agent import MPCAgent
from .backends import LEARNED_IMPLS, make_learned_dynamics
from .backends.learned import torch_matmul_precision
from .config import MODEL_TYPES, PlannerConfig, default_elites, paper_planner
from .data import Dataset, load_level
from .experiments import PRECISIONS
from .tasks import Task

LEARNER_UPDATES = 10_000
"""Gradient updates per round's model when ``--learner-updates`` is not given."""


@dataclass(frozen=True)
class LearnerConfig:
    """How the learning agent's rounds train and plan; validated on construction."""

    model: str = "det"
    """The rounds' ensemble: 'det' or 'stoch' (the paper's network and loss for the task)."""
    updates: int = LEARNER_UPDATES
    """Gradient updates of each round's model (trained from scratch on all rounds so far)."""
    particles: int | None = None
    """Planning particles of the rounds' CEM agent (None: the paper's for the task)."""
    noise: float = 0.0
    """Std of the Gaussian exploration noise on the executed actions, in half action ranges."""
    train: Mapping[str, Any] = field(default_factory=dict)
    """Further TrainConfig overrides (e.g. a scale's hidden_layers, hidden_units, batch_size)."""
    planner: Mapping[str, Any] = field(default_factory=dict)
    """Further PlannerConfig overrides (e.g. a scale's horizon)."""
    backend: str | None = None
    """Learned-model implementation the rounds plan with (LEARNED_IMPLS; None: warp-graph on CUDA,
    torch on the CPU). How it runs, not what: not part of the settings hash."""
    precision: str = "fp32"
    """Matmul precision the rounds plan with (kernels.rollout.PRECISIONS: tf32, or fp16/bf16 mixed
    precision, is faster on a GPU's tensor cores for wide networks such as finger's 4 x 512). Training
    stays fp32. Like ``backend`` how the agent runs, not what it is: not part of the settings hash;
    each level's metadata records it (``planner_precision``)."""

    def __post_init__(self) -> None:
        if self.model not in MODEL_TYPES:
            raise ValueError(f"--learner-model {self.model!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
        if isinstance(self.updates, bool) or not isinstance(self.updates, int) or self.updates < 1:
            raise ValueError(f"--learner-updates {self.updates!r} is not allowed; it must be an integer >= 1")
        if self.particles is not None and (isinstance(self.particles, bool) or not isinstance(self.particles, int)
                                           or self.particles < 2):
            raise ValueError(f"--learner-particles {self.particles!r} is not allowed; it must be an integer >= 2")
        if not (isinstance(self.noise, (int, float)) and math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"--learner-noise {self.noise!r} is not allowed; it must be a finite number >= 0")
        if self.backend is not None and self.backend not in LEARNED_IMPLS:
            raise ValueError(f"--learner-backend {self.backend!r} is not known; allowed: {', '.join(LEARNED_IMPLS)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--learner-precision {self.precision!r} is not known; allowed: {', '.join(PRECISIONS)}")

    def settings(self) -> dict:
        """What decides the rounds' data (hashed into every learner level's settings)."""
        return dict(model=self.model, updates=self.updates, particles=self.particles, noise=self.noise,
                    train=dict(sorted(self.train.items())), planner=dict(sorted(self.planner.items())))

    def train_config(self, task: str, seed: int):
        """The TrainConfig of every round's model."""
        from .config import paper_train_config
        return paper_train_config(task, self.model, **dict(self.train, updates=self.updates, seed=seed))

    def planner_config(self, task: Task, plan_dt: float) -> PlannerConfig:
        """The paper's planner for the task at the model's step, with the learner's overrides."""
        cfg = paper_planner(task.domain)
        changes = dict(self.planner, plan_dt=plan_dt)
        if self.particles is not None:
            changes.update(n_particles=self.particles, n_elites=default_elites(self.particles, cfg.n_elites))
        return cfg.replace(**changes)


def round_model_path(out: Path, level: int, settings_hash: str) -> Path:
    """Where round ``level``'s model lives: ``out/learner/round_<level>-<hash>/model.pt``."""
    return Path(out) / "learner" / f"round_{level}-{settings_hash[:8]}" / "model.pt"


def learner_round_settings(task: Task, level: int, learner: LearnerConfig, *, seed: int, max_steps: int,
                           n_episodes: int, previous: list[str]) -> dict:
    """The settings (hashed) of learner round ``level`` >= 1, given the settings hashes of rounds 0 .. level-1."""
    tc = learner.train_config(task.name, seed)
    return dict(task=task.name, level=level, source="learner", learner=learner.settings(), train=tc.to_dict(),
                seed=seed, max_steps=max_steps, n_episodes=n_episodes, base_dt=task.base_dt, previous=list(previous))


def collect_round(task: Task, level: int, n_episodes: int, *, out: Path, seed: int, max_steps: int, n_envs: int,
                  device: torch.device, learner: LearnerConfig, previous: list[str], progress: bool = True) -> dict:
    """Trains round ``level``'s model on levels 0 .. level-1 of ``out`` and collects the level with it.

    Returns the level's metadata (as collect_level). Raises warpmb.train.TrainingDiverged when the
    round's model diverges (the earlier rounds stay on disk).
    """
    from .collect import LevelRule, collect_level, finished_level
    from .checkpoints import load_checkpoint
    from .train import train

    settings = learner_round_settings(task, level, learner, seed=seed, max_steps=max_steps, n_episodes=n_episodes,
                                      previous=previous)
    h = storage.settings_hash(settings)
    done = finished_level(task, out, level, h, n_envs)
    if done is not None:  # no model to train
        return done
    ckpt = round_model_path(out, level, h)
    for stale in (out / "learner").glob(f"round_{level}-*"):  # models of this round's earlier settings
        if stale != ckpt.parent:
            shutil.rmtree(stale, ignore_errors=True)
    data = Dataset(task.name, task.base_dt, {j: load_level(out / f"level_{j}.npz", task.name, task.base_dt)
                                             for j in range(level)})
    tc = learner.train_config(task.name, seed)
    n_train = data.split("train").n_episodes
    print(f"warpmb: learner round {level}: training a {learner.model} ensemble on levels 0-{level - 1} "
          f"({n_train} train episode{'s' if n_train != 1 else ''}, {tc.updates} updates)", file=sys.stderr)
    train(tc, data, ckpt, device=device, progress=progress, dataset_path=str(out), cuda_graph=device.type == "cuda")
    net, info = load_checkpoint(ckpt, device)
    impl = learner.backend or ("warp-graph" if device.type == "cuda" else "torch")
    cfg = learner.planner_config(task, float(info["dt"]))
    dyn = make_learned_dynamics(net, task, impl, seed=seed * 7919 + level, precision=learner.precision)

    def make_agent(n: int, torch_seed: int) -> MPCAgent:
        return MPCAgent(task, cfg, dyn, n, device, seed=torch_seed, warp_planner=impl == "warp-graph")

    last = info["history"][-1]["loss"] if info["history"] else None
    extra = dict(model=str(ckpt.relative_to(out)), model_settings_hash=storage.settings_hash(tc.to_dict()),
                 model_train_time_s=float(info["train_time_s"]), model_final_loss=last, planner_backend=impl,
                 planner_precision=learner.precision)
    with torch_matmul_precision(learner.precision):  # torch's TF32 flag is process-wide: set for this round only
        return collect_level(task, level, n_episodes, out=out, seed=seed, max_steps=max_steps, n_envs=n_envs,
                             device=device, backend="learned", progress=progress, rule=LevelRule(noise=learner.noise),
                             settings=settings, make_agent=make_agent, extra_meta=extra)
