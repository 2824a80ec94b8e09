"""The paper's experiments as declarative grids, and the scales they run at.

An experiment is a name, a one-line description, its settings and the tasks it applies to. A
setting names the model (``det``, ``stoch`` or ``true``: the simulator) and its overrides of the
training configuration (``warpmb.train.TrainConfig`` fields) and of the planner
(``warpmb.config.PlannerConfig`` fields); everything else is the paper's table for the task. A
scale fixes the budget: the dataset (levels, episodes per level, episode length), the updates, the
snapshot interval of the learning curves and the evaluation episodes. ``warpmb.jobs`` turns
(experiment, setting, task, seed, scale) into one job.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .config import MODEL_TYPES, paper_model
from .tasks import TASK_NAMES, get_task

MODELS = ("det", "stoch", "true")
DATA_SOURCES = ("mpc", "learner", "mpc-starts")
"""As warpmb.collect.SOURCES (a test checks they agree; experiments stay free of collect's imports)."""
PRECISIONS = ("fp32", "tf32", "fp16", "bf16")
"""As warpmb.kernels.rollout.PRECISIONS (a test checks they agree): a learned model's matmul precision
when it plans."""

FIVE_DOMAINS = ("cartpole-swingup", "finger-spin", "ball_in_cup-catch", "walker-walk", "humanoid-stand")
"""The paper's five test domains (Fig. 2 and Fig. 6)."""
FOUR_DOMAINS = FIVE_DOMAINS[:4]
"""The domains of the ablations: the humanoid fails with every learned model (paper, Sec. 4)."""
WALKER_TASKS = ("walker-stand", "walker-walk", "walker-run")

TIMESTEPS = (0.005, 0.01, 0.02, 0.025, 0.04, 0.05, 0.1)
"""Model time steps of the time-discretization ablation: 1/200 ... 1/10 s (those that are multiples
of a task's dataset step apply to it)."""
REPLAN_INTERVALS = (0.01, 0.02, 0.04, 0.1)
"""Seconds between replans of the replan-frequency ablation (the paper's default is 1/100 s)."""

PENALTIES = (0.0, 0.3, 1.0, 3.0)
"""Disagreement penalties lambda of the planner (PlannerConfig.disagreement_penalty; 0 is the paper's)."""
NLL_BETAS = (0.0, 0.5, 1.0)
"""beta of the Gaussian head's beta-NLL (TrainConfig.nll_beta; 0 is the paper's NLL)."""
STOCH_HORIZONS = (1, 3, 5, 10)
"""Multi-step NLL horizons of the stochastic ensembles (TrainConfig.horizon; 1 is the paper's)."""
LOG_STD_CAPS = (1.0, 0.3, 0.1)
"""Upper std bounds s_max (normalised units) of the log-std head in the std-head experiment (1 is the
paper's std head's s_max, whose supremum is 1.31)."""

NETWORK_KEYS = ("hidden_layers", "hidden_units", "activation", "input_noise")
"""What Setting.network_of takes from the other model type's paper settings: the network and its input
noise, not the fitting (learning rate, batch, loss horizon) nor the model step."""

LOG_STD_HORIZON = 5
"""The multi-step NLL horizon of the std-head experiment's last setting (the tightest cap with the loss
the det ensembles train with: the capped NLL alone lets the open-loop mean drift)."""


@dataclass(frozen=True)
class Setting:
    """One point of an experiment's grid."""

    label: str
    """Legend label, unique within the experiment (also names the job's folder)."""
    model: str = "det"
    """'det' (deterministic ensemble), 'stoch' (Gaussian ensemble) or 'true' (the simulator)."""
    train: Mapping[str, Any] = field(default_factory=dict)
    """TrainConfig overrides (e.g. horizon, ensemble_size, input_noise, dt, schedule, levels)."""
    planner: Mapping[str, Any] = field(default_factory=dict)
    """PlannerConfig overrides (e.g. replan_interval)."""
    train_task: str | None = None
    """Train on this task's data and plan on the job's task (None: the job's task)."""
    flop_members: int | None = None
    """Fixed compute: pick the hidden width so that ensemble_size x FLOPs of one member equals
    flop_members x FLOPs of the scale's network (the planning step's FLOPs then stay equal)."""
    same_horizon_span: bool = False
    """With another model step dt, scale the multi-step loss horizon H to cover the paper's H x dt."""
    x: float | str | None = None
    """The setting's value on a sweep plot's x axis (None: the label)."""
    data_source: str = "mpc"
    """Where the training data come from (warpmb.collect.SOURCES): 'mpc' (the true model's MPC agent made
    weaker), 'learner' (the learning agent's rounds) or 'mpc-starts' (the mpc levels as 4x the episodes of
    a quarter the length); every source at the scale's transition budget."""
    precision: str = "fp32"
    """The learned model's matmul precision when it plans (evaluate's --precision; training is fp32)."""
    gaussian_mean: bool = False
    """Plan with a stochastic ensemble's mean (evaluate's --gaussian-mean: no sampling), the model the
    same setting without it trains."""
    network_of: str | None = None
    """Train with the network of the other model type's paper settings for the domain ('det' or 'stoch':
    NETWORK_KEYS, its hidden layers, units, activation and input noise) in place of the model's own; the
    scale's and the setting's train overrides still apply over it (None: the model's own network)."""

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model {self.model!r} is not known; allowed: {', '.join(MODELS)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision {self.precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
        if self.precision != "fp32" and self.model == "true":
            raise ValueError(f"precision {self.precision!r} applies to a learned model; the true model plans in fp32/fp64")
        if self.data_source not in DATA_SOURCES:
            raise ValueError(f"data source {self.data_source!r} is not known; allowed: {', '.join(DATA_SOURCES)}")
        if self.gaussian_mean and self.model != "stoch":
            raise ValueError(f"gaussian_mean plans a stochastic ensemble's mean; model {self.model!r} has none")
        if self.network_of is not None and (self.model == "true" or self.network_of not in MODEL_TYPES):
            raise ValueError(f"network_of {self.network_of!r} needs a learned model and one of "
                             f"{', '.join(MODEL_TYPES)} (model {self.model!r})")

    @property
    def slug(self) -> str:
        """The label as a file name."""
        return re.sub(r"[^A-Za-z0-9.+-]+", "_", self.label).strip("_")

    def applies(self, task: str) -> bool:
        """False where the setting cannot run on ``task`` (a model step that is no multiple of its data step)."""
        dt = self.train.get("dt")
        if dt is None:
            return True
        m = dt / get_task(self.train_task or task).base_dt
        return abs(m - round(m)) < 1e-9 and round(m) >= 1


@dataclass(frozen=True)
class Experiment:
    """A named grid of settings over tasks."""

    name: str
    doc: str
    """One line, shown by ``--help``."""
    settings: tuple[Setting, ...] | Callable[[tuple[str, ...]], list[tuple[Setting, str]]]
    """The settings (each applied to every task), or a function tasks -> [(setting, task)]."""
    default_tasks: tuple[str, ...] = FOUR_DOMAINS
    allowed_tasks: tuple[str, ...] = TASK_NAMES
    curves: bool = True
    """Evaluate every snapshot (learning curves); False: the final model only."""
    plots: tuple[str, ...] = ("curves",)
    """What warpmb.report draws: 'curves' (reward and MSE vs updates), 'sweep' (final reward vs the
    settings' x), 'hist' (reward discrepancy), 'table' (the walker-transfer table)."""
    x_label: str = "setting"

    def grid(self, tasks: tuple[str, ...]) -> list[tuple[Setting, str]]:
        """(setting, task) pairs of this experiment for ``tasks``, settings that do not apply left out."""
        if callable(self.settings):
            pairs = self.settings(tasks)
        else:
            pairs = [(s, t) for t in tasks for s in self.settings]
        return [(s, t) for s, t in pairs if s.applies(t)]


def _both(label: str, x: float | str | None = None, **train: Any) -> tuple[Setting, Setting]:
    return (Setting(f"det {label}", "det", train, x=x), Setting(f"stoch {label}", "stoch", train, x=x))


def _walker_transfer(tasks: tuple[str, ...]) -> list[tuple[Setting, str]]:
    """Models trained on each walker task in ``tasks`` plan on every one of them; the true model too."""
    pairs = [(Setting("true", "true", x="true"), t) for t in tasks]
    for src in tasks:
        for m in ("det", "stoch"):
            pairs += [(Setting(f"{m} from {src}", m, train_task=src, x=src), t) for t in tasks]
    return pairs


TRUE_DET_STOCH = (Setting("true", "true"), Setting("det", "det"), Setting("stoch", "stoch"))
BEYOND_TASKS = ("cartpole-swingup", "finger-spin", "walker-walk")
"""Default tasks of the experiments beyond the paper (those of the README's small-scale det-vs-stoch study)."""


def _log_std_head(s_max: float, horizon: int | None = None, det_network: bool = False,
                  mean: bool = False) -> Setting:
    """The std-head experiment's stochastic ensemble with the log-std head at ``s_max`` (left out of the
    settings at the default 1), where given the multi-step NLL over ``horizon`` steps, with
    ``det_network`` the det ensemble's network (Setting.network_of), and with ``mean`` planned on its
    mean (Setting.gaussian_mean)."""
    label, train, x = "stoch log-std", {"std_param": "log-std"}, f"log-std {s_max:g}"
    if s_max != 1:
        label, train = f"{label} s_max={s_max:g}", dict(train, s_max=s_max)
    if horizon is not None:
        label, train, x = f"{label} H={horizon}", dict(train, horizon=horizon), f"{x}, H={horizon}"
    if det_network:
        label, x = f"{label} det-net", f"{x}, det net"
    if mean:
        label, x = f"{label} mean", f"{x}, mean"
    return Setting(label, "stoch", train, x=x, network_of="det" if det_network else None, gaussian_mean=mean)


def _stoch_sweep(name: str, doc: str, symbol: str, train_field: str, values: tuple, x_label: str) -> Experiment:
    """Stochastic ensembles with TrainConfig ``train_field`` at each of ``values`` (labels 'stoch SYMBOL=v'),
    the paper's det and true models beside them for reference (beyond the paper)."""
    return Experiment(name, f"{doc}; det and true models for reference (beyond the paper)",
                      (Setting("true", "true"), Setting("det", "det"))
                      + tuple(Setting(f"stoch {symbol}={v:g}", "stoch", {train_field: v}, x=v) for v in values),
                      default_tasks=BEYOND_TASKS, curves=False, plots=("sweep",), x_label=x_label)


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("det-vs-stoch", "deterministic vs stochastic ensembles (and the true model) on the five "
               "domains (Fig. 2)", TRUE_DET_STOCH, default_tasks=FIVE_DOMAINS),
    Experiment("multistep-horizon", "deterministic ensembles, multi-step loss horizon H in 1, 3, 5, 10, 20 (Fig. 3)",
               tuple(Setting(f"H={h}", "det", {"horizon": h}, x=h) for h in (1, 3, 5, 10, 20)),
               plots=("curves", "sweep"), x_label="multi-step horizon H"),
    Experiment("ensemble-size", "1, 2, 3, 5, 10 members, deterministic and stochastic (Fig. 4)",
               tuple(s for e in (1, 2, 3, 5, 10) for s in _both(f"E={e}", e, ensemble_size=e)),
               plots=("curves", "sweep"), x_label="ensemble members"),
    Experiment("input-noise", "input noise lambda in 0, 1e-3, 1e-2, 5e-2, 1e-1, both model types (Fig. 5)",
               tuple(s for lam in (0.0, 1e-3, 1e-2, 5e-2, 1e-1) for s in _both(f"noise={lam:g}", lam, input_noise=lam)),
               plots=("curves", "sweep"), x_label="input noise lambda"),
    Experiment("timestep", "model time step 1/200 ... 1/10 s, both model types (appendix)",
               tuple(Setting(f"{m} dt=1/{round(1 / dt)}", m, {"dt": dt}, same_horizon_span=True, x=dt)
                     for dt in TIMESTEPS for m in ("det", "stoch")),
               plots=("curves", "sweep"), x_label="model time step [s]"),
    Experiment("dataset-level", "train on each competence level separately, both model types (appendix)",
               tuple(s for lv in range(5) for s in _both(f"level {lv}", lv, levels=(lv,))),
               curves=False, plots=("sweep",), x_label="dataset (competence level)"),
    Experiment("walker-transfer", "train on one walker task, plan on all three (appendix table)",
               _walker_transfer, default_tasks=WALKER_TASKS, allowed_tasks=WALKER_TASKS, curves=False,
               plots=("table",)),
    Experiment("replan-interval", "replan every 1/100 ... 1/10 s: true, det and stoch models (appendix)",
               tuple(Setting(f"{m} replan={r:g}s", m, planner={"replan_interval": r}, x=r)
                     for r in REPLAN_INTERVALS for m in ("true", "det", "stoch")),
               curves=False, plots=("sweep",), x_label="replan interval [s]"),
    Experiment("horizon-schedule", "multi-step horizon grown linearly from 1 to H = 3, 5, 10, 20 (appendix)",
               tuple(Setting(f"schedule H={h}", "det", {"horizon": h, "schedule": True}, x=h) for h in (3, 5, 10, 20)),
               plots=("curves", "sweep"), x_label="final multi-step horizon H"),
    Experiment("reward-discrepancy", "predicted minus observed reward of the chosen plans: true, det, stoch "
               "(Fig. 6)", TRUE_DET_STOCH, default_tasks=FIVE_DOMAINS, curves=False, plots=("hist",)),
    Experiment("disagreement-penalty", "rank plans by the members' mean return less lambda x their std, "
               "lambda in 0, 0.3, 1, 3: det and stoch models, the true model for reference (beyond the paper)",
               (Setting("true", "true"),)
               + tuple(Setting(f"{m} penalty={lam:g}", m, planner={"disagreement_penalty": lam}, x=lam)
                       for lam in PENALTIES for m in ("det", "stoch")),
               default_tasks=BEYOND_TASKS, curves=False, plots=("sweep",), x_label="disagreement penalty lambda"),
    _stoch_sweep("beta-nll", "stochastic ensembles trained with the beta-NLL, beta in 0 (the paper's NLL), 0.5, 1",
                 "beta", "nll_beta", NLL_BETAS, "beta of the beta-NLL"),
    _stoch_sweep("stoch-multistep", "stochastic ensembles trained with the multi-step NLL (the mean fed back), "
                 "H in 1 (the paper's), 3, 5, 10", "H", "horizon", STOCH_HORIZONS, "multi-step NLL horizon H"),
    Experiment("std-head", "stochastic ensembles whose Gaussian head bounds the log-std (PETS's parametrisation), "
               "s_max in 1, 0.3, 0.1 (and 0.1 with the multi-step NLL, H=5), beside the paper's std head (s_max 1, "
               "supremum 1.31); det and true models for reference; head against network: the det ensemble with "
               "the stochastic one's network and the H=5 log-std head with the det one's; both H=5 heads also planned "
               "on their mean (beyond the paper)",
               (Setting("true", "true"), Setting("det", "det"), Setting("stoch std", "stoch", x="std 1"))
               + tuple(_log_std_head(v) for v in LOG_STD_CAPS) + (_log_std_head(LOG_STD_CAPS[-1], LOG_STD_HORIZON),
                                                                  _log_std_head(LOG_STD_CAPS[-1], LOG_STD_HORIZON, mean=True))
               + (Setting("det stoch-net", "det", x="det, stoch net", network_of="stoch"),
                  _log_std_head(LOG_STD_CAPS[-1], LOG_STD_HORIZON, det_network=True),
                  _log_std_head(LOG_STD_CAPS[-1], LOG_STD_HORIZON, det_network=True, mean=True)),
               default_tasks=BEYOND_TASKS, curves=False, plots=("sweep",), x_label="Gaussian head, s_max"),
    Experiment("data-source", "training data from the true model's MPC agent (mpc), from the learning agent's "
               "rounds (learner), and from the mpc levels as 4x the episodes of a quarter the length (mpc-starts), "
               "at equal transitions: det and stoch ensembles, the true model for reference (beyond the paper)",
               (Setting("true", "true", x="true"),)
               + tuple(Setting(f"{m} {src}", m, x=src, data_source=src) for src in DATA_SOURCES for m in ("det", "stoch")),
               default_tasks=BEYOND_TASKS, curves=False, plots=("sources",), x_label="data source"),
    Experiment("precision", "one checkpoint planned with fp32, fp16 and bf16 matmuls (mixed precision: 16-bit "
               "weights, inputs and activations, fp32 accumulation, state and rewards): det and stoch ensembles, "
               "the true model for reference (beyond the paper)",
               (Setting("true", "true", x="true"),)
               + tuple(Setting(f"{m} {p}", m, x=p, precision=p) for m in ("det", "stoch") for p in ("fp32", "fp16", "bf16")),
               default_tasks=("cartpole-swingup", "walker-walk"), curves=False, plots=("bars",), x_label="matmul precision"),
    Experiment("fixed-compute", "ensemble size against network width at the FLOPs of 5 members per planning "
               "step (the paper's open question)",
               tuple(Setting(f"{m} E={e}", m, {"ensemble_size": e}, flop_members=5, x=e)
                     for e in (1, 2, 3, 5, 10) for m in ("det", "stoch")),
               plots=("curves", "sweep"), x_label="ensemble members (width for equal FLOPs)"),
)}


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
    return EXPERIMENTS[name]


# --------------------------------------------------------------------------------------------------
# Scales


@dataclass(frozen=True)
class Scale:
    """The budget of every job of a run."""

    name: str
    doc: str
    levels: tuple[int, ...]
    """Competence levels collected (warpmb.collect.LEVELS)."""
    episodes_per_level: int
    max_steps: int | None
    """Control steps per collected episode (None: the task's full episode)."""
    updates: int
    """Gradient updates per model."""
    snapshot_every: int
    """Updates between the snapshots the planner evaluates (the points of a learning curve)."""
    log_every: int
    """Updates per loss-history record (divides snapshot_every)."""
    eval_episodes: int
    """Evaluation episodes per snapshot (run side by side)."""
    eval_max_steps: int | None
    """Control steps per evaluation episode (None: the full episode)."""
    train: Mapping[str, Any] = field(default_factory=dict)
    """TrainConfig overrides at this scale (before the setting's)."""
    planner: Mapping[str, Any] = field(default_factory=dict)
    """PlannerConfig overrides at this scale (before the setting's)."""

    def __post_init__(self) -> None:
        if self.snapshot_every % self.log_every or self.updates % self.snapshot_every:
            raise ValueError(f"scale {self.name}: log_every must divide snapshot_every, which must divide updates")

    @property
    def n_snapshots(self) -> int:
        return self.updates // self.snapshot_every

    @property
    def job_suffix(self) -> str:
        """Ends every job id of the scale: ``-snap<N>`` where its snapshot interval N is not that of the
        scale of its name in SCALES (with_snapshots), so that a store keeps both runs' records; else ""."""
        own = SCALES.get(self.name)
        return "" if own is None or own.snapshot_every == self.snapshot_every else f"-snap{self.snapshot_every}"

    def with_snapshots(self, every: int) -> "Scale":
        """This scale with a snapshot every ``every`` updates (``updates``: the final model only). Its
        jobs' ids end in ``-snap<every>`` unless that is the scale's own interval.

        Raises:
          ValueError: ``every`` does not divide the updates or is no multiple of log_every.
        """
        if every < 1 or self.updates % every or every % self.log_every:
            raise ValueError(f"--snapshot-every {every} is not allowed at {self.name} scale: it must divide its "
                             f"{self.updates} updates and be a multiple of its log_every {self.log_every}")
        return dataclasses.replace(self, snapshot_every=every)


SCALES: dict[str, Scale] = {s.name: s for s in (
    Scale("smoke", "every experiment end to end on a CPU in minutes: 2 levels x 2 episodes of 100 steps, "
          "2x32 networks, 30 updates, 1 evaluation episode of 20 steps, 16 particles over 0.2 s",
          levels=(0, 1), episodes_per_level=2, max_steps=100, updates=30, snapshot_every=15, log_every=5,
          eval_episodes=1, eval_max_steps=20,
          train={"hidden_layers": 2, "hidden_units": 32, "batch_size": 32}, planner={"n_particles": 16, "horizon": 0.2}),
    Scale("small", "a first GPU look in about ten minutes of one GPU per task: 5 levels x 20 episodes of 500 "
          "steps, the paper's networks, 12k updates, snapshots every 6k, 2 full evaluation episodes per snapshot",
          levels=(0, 1, 2, 3, 4), episodes_per_level=20, max_steps=500, updates=12_000, snapshot_every=6_000,
          log_every=100, eval_episodes=2, eval_max_steps=None),
    Scale("medium", "the paper's 500 episodes per task at 5 s each: 5 levels x 100 episodes of 500 steps, the "
          "paper's networks, 20k updates, snapshots every 10k, 2 full evaluation episodes per snapshot",
          levels=(0, 1, 2, 3, 4), episodes_per_level=100, max_steps=500, updates=20_000, snapshot_every=10_000,
          log_every=100, eval_episodes=2, eval_max_steps=None),
    Scale("paper", "the paper's budget: 5 levels x 100 episodes (full length), 100k updates, snapshots "
          "every 5k, 5 full evaluation episodes",
          levels=(0, 1, 2, 3, 4), episodes_per_level=100, max_steps=None, updates=100_000, snapshot_every=5_000,
          log_every=100, eval_episodes=5, eval_max_steps=None),
)}


def get_scale(name: str) -> Scale:
    if name not in SCALES:
        raise ValueError(f"unknown scale {name!r}; known: {', '.join(SCALES)}")
    return SCALES[name]


# --------------------------------------------------------------------------------------------------
# Settings that depend on the task


WIDTH_STEP = 8
"""Hidden widths chosen by the fixed-compute ablation are multiples of this (within ~5% of the FLOP
budget for the paper's networks; the tiled Warp rollout takes widths that its chunk, 16 by default,
divides, and the per-step Warp path the others)."""


def width_for_budget(task: str, model: str, layers: int, base_width: int, members: int, budget_members: int) -> int:
    """The hidden width w (a multiple of WIDTH_STEP) whose ``members`` x FLOPs is nearest to
    ``budget_members`` x FLOPs of width ``base_width`` (same depth, same task)."""
    t = get_task(task)
    m = paper_model(t.domain, model).replace(hidden_layers=layers)
    flops = lambda w: m.replace(hidden_units=w).flops_per_row_step(t.obs_dim, t.act_dim)  # noqa: E731
    budget = budget_members * flops(base_width)
    widths = range(WIDTH_STEP, 2048 + 1, WIDTH_STEP)
    return min(widths, key=lambda w: abs(members * flops(w) - budget))


def horizon_for_span(task: str, model: str, horizon: int, dt: float) -> int:
    """H covering the paper's H x dt of the model type at model step ``dt`` (H = 1 stays 1)."""
    if horizon <= 1:
        return horizon
    paper_dt = paper_model(get_task(task).domain, model).dt
    return max(1, math.floor(horizon * paper_dt / dt + 0.5))
