"""The configurations of the experiment and the paper's settings per task (appendix tables), in one place.

- ``PlannerConfig``: the CEM-MPC planner; ``paper_planner(domain)`` the paper's MPC table.
- ``ModelConfig``: a learned model's network and fitting hyperparameters; ``paper_model(domain, kind)``
  the paper's hyperparameter table.
- ``TrainConfig``: one training run (a task, a ModelConfig, and what only the run decides: updates,
  loss variant, seed, data selection, bookkeeping); ``paper_train_config(task, kind, **overrides)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from .data import WINDOW_OFFSETS
from .ensemble import ACTIVATIONS, HEADS, HIDDEN_LAYERS_RANGE, HIDDEN_UNITS_RANGE, STD_PARAMS
from .storage import settings_dict
from .tasks import TASK_NAMES, get_task

EXECUTE_MODES = ("argmax", "mean")


@dataclass(frozen=True)
class PlannerConfig:
    """CEM-MPC settings. Times are in seconds; every field is validated on construction."""

    horizon: float
    """Planning horizon [s]."""
    plan_dt: float
    """Time step of the planned action sequence and of the dynamics model [s]."""
    cp_dt: float
    """Spacing of the control points [s]; actions are linearly interpolated between them."""
    n_particles: int = 200
    """Sampled action sequences per environment and iteration."""
    n_iterations: int = 1
    """CEM iterations per planning step."""
    n_elites: int = 20
    """Elites that set the next mean and std (used when n_iterations > 1 or execute='mean')."""
    sigma: float = 0.5
    """Std of the exploration noise, in action units."""
    beta: float = 2.0
    """Colored-noise exponent: 0 is white noise, larger is smoother (iCEM)."""
    execute: str = "argmax"
    """'argmax': execute the best sampled sequence; 'mean': execute the elite mean."""
    replan_interval: float = 0.01
    """Time between replans [s]; the plan is shifted by this much before the next one."""
    momentum: float = 0.0
    """Weight of the old mean/std in the CEM update (0 = replace by the elite statistics)."""
    std_floor: float = 0.01
    """Lower bound of the sampling std after an update."""
    include_mean: bool = True
    """Evaluate the (shifted) current mean as one of the particles, without noise."""
    disagreement_penalty: float = 0.0
    """lambda >= 0: sequences are ranked by mean_e R_e - lambda * std_e R_e over the ensemble members'
    returns R_e (a learned ensemble rolled out with each member fixed); 0 is the paper's mean return."""

    def __post_init__(self) -> None:
        _positive(self, "horizon", "plan_dt", "cp_dt", "replan_interval")
        _positive_int(self, "n_particles", "n_iterations", "n_elites")
        if self.plan_dt > self.horizon:
            raise ValueError(f"plan_dt={self.plan_dt} must be <= horizon={self.horizon}")
        if self.n_elites > self.n_particles:
            raise ValueError(f"n_elites={self.n_elites} must be in [1, n_particles={self.n_particles}]")
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"sigma={self.sigma} must be >= 0")
        if not (math.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"beta={self.beta} must be >= 0")
        if self.execute not in EXECUTE_MODES:
            raise ValueError(f"execute={self.execute!r} must be one of {EXECUTE_MODES}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum={self.momentum} must be in [0, 1)")
        if self.std_floor < 0:
            raise ValueError(f"std_floor={self.std_floor} must be >= 0")
        if not (math.isfinite(self.disagreement_penalty) and self.disagreement_penalty >= 0):
            raise ValueError(f"disagreement_penalty={self.disagreement_penalty} must be finite and >= 0")

    @property
    def n_steps(self) -> int:
        """Planned steps over the horizon."""
        return max(1, math.ceil(self.horizon / self.plan_dt - 1e-9))

    @property
    def n_control_points(self) -> int:
        return max(1, math.ceil(self.horizon / self.cp_dt - 1e-9))

    def settings(self) -> dict:
        """The fields as a dict for settings hashes; a zero disagreement_penalty is left out, so results
        stored before the option existed keep their hashes."""
        return settings_dict(self, added_later=("disagreement_penalty",))

    def replace(self, **changes) -> "PlannerConfig":
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


def _positive(cfg, *names: str) -> None:
    for n in names:
        v = getattr(cfg, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{n}={v} must be a finite number > 0")


def _positive_int(cfg, *names: str) -> None:
    for n in names:
        v = getattr(cfg, n)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{n}={v} must be an integer >= 1")


# The paper's MPC table (appendix; deterministic-model time step as the planning step). The elite
# count only matters for execute="mean" or several iterations: max(particles / 10, 2) as MuJoCo MPC.
_PAPER_MPC: dict[str, PlannerConfig] = {
    "cartpole": PlannerConfig(horizon=1.25, plan_dt=0.01, cp_dt=1 / 50, n_particles=200, n_elites=20,
                              sigma=0.5, beta=2.0, replan_interval=0.01),
    "finger": PlannerConfig(horizon=0.25, plan_dt=0.01, cp_dt=1 / 75, n_particles=500, n_elites=50,
                            sigma=1.0, beta=3.0, replan_interval=0.01),
    "ball_in_cup": PlannerConfig(horizon=0.75, plan_dt=0.04, cp_dt=1 / 25, n_particles=200, n_elites=20,
                                 sigma=0.5, beta=3.0, replan_interval=0.01),
    "walker": PlannerConfig(horizon=0.5, plan_dt=0.01, cp_dt=1 / 20, n_particles=200, n_elites=20,
                            sigma=1.0, beta=2.0, replan_interval=0.01),
    "humanoid": PlannerConfig(horizon=0.5, plan_dt=0.02, cp_dt=1 / 50, n_particles=500, n_elites=50,
                              sigma=0.75, beta=1.5, replan_interval=0.02),
}


def default_elites(n_particles: int, paper_elites: int) -> int:
    """The elites of a planner with ``n_particles`` where no count is given: the paper's, at most one per 10
    particles, at least 2, and never more than the particles."""
    return min(n_particles, max(2, min(paper_elites, n_particles // 10)))


def paper_planner(domain: str) -> PlannerConfig:
    """The paper's MPC settings for a dm_control domain (cartpole, finger, ball_in_cup, walker, humanoid)."""
    if domain not in _PAPER_MPC:
        raise ValueError(f"no paper MPC settings for domain {domain!r}; known: {', '.join(_PAPER_MPC)}")
    return _PAPER_MPC[domain]


MODEL_TYPES = ("det", "stoch")
"""Model types of the command lines: 'det' (deterministic head, MSE) and 'stoch' (Gaussian head, NLL)."""

_HEAD_OF_TYPE = {"det": "deterministic", "stoch": "gaussian"}


@dataclass(frozen=True)
class ModelConfig:
    """A learned dynamics model and how it is fitted (one row of the paper's appendix hyperparameter
    table); validated on construction with a ValueError that names the command-line flag."""

    head: str
    """'deterministic' or 'gaussian'."""
    hidden_layers: int
    """Hidden layers of every member (warpmb.ensemble.HIDDEN_LAYERS_RANGE)."""
    hidden_units: int
    """Width of every hidden layer (warpmb.ensemble.HIDDEN_UNITS_RANGE)."""
    activation: str
    """'swish', 'relu' or 'elu'."""
    dt: float
    """Model time step [s] (a multiple of the dataset's base step)."""
    learning_rate: float
    """Adam's learning rate."""
    batch_size: int
    """Windows per member per update."""
    multistep_horizon: int
    """Steps of the multi-step loss (1 = the 1-step loss)."""
    ensemble_size: int = 5
    """Members, each with its own initialisation and minibatches."""
    input_noise: float = 0.0
    """lambda of the input noise lambda * L_D * omega."""
    s_min: float = 1e-3
    """Lower std bound of the Gaussian head (normalised output units)."""
    s_max: float = 1.0
    """Upper std bound of the Gaussian head (normalised output units)."""
    std_param: str = "std"
    """What the Gaussian head's raw std units are bounded as (warpmb.ensemble.STD_PARAMS): 'std' (the
    default, every earlier run) or 'log-std' (PETS's)."""

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head {self.head!r} is not known; allowed: {', '.join(HEADS)}")
        for name in ("multistep_horizon", "ensemble_size", "batch_size", "hidden_layers", "hidden_units"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--{_flag(name)} {v!r} is not allowed; it must be an integer >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"--activation {self.activation!r} is not known; allowed: {', '.join(ACTIVATIONS)}")
        for name in ("dt", "learning_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"--{_flag(name)} {v!r} is not allowed; it must be a finite number > 0")
        if not (isinstance(self.input_noise, (int, float)) and math.isfinite(self.input_noise)
                and self.input_noise >= 0):
            raise ValueError(f"--noise {self.input_noise!r} is not allowed; it must be a finite number >= 0")
        for name, (lo, hi) in (("hidden_layers", HIDDEN_LAYERS_RANGE), ("hidden_units", HIDDEN_UNITS_RANGE)):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"--{_flag(name)} {v} is not allowed; it must be in [{lo}, {hi}]")
        if not (math.isfinite(self.s_min) and self.s_min > 0 and math.isfinite(self.s_max)
                and self.s_max > self.s_min):
            raise ValueError(f"--s-min {self.s_min} / --s-max {self.s_max} are not allowed; they must be "
                             "finite with 0 < s_min < s_max")
        if self.std_param not in STD_PARAMS:
            raise ValueError(f"--std-param {self.std_param!r} is not known; allowed: {', '.join(STD_PARAMS)}")
        if self.std_param != "std" and self.head != "gaussian":
            raise ValueError(f"--std-param {self.std_param} applies to --model stoch only (the deterministic "
                             "head has no std)")

    @property
    def model_type(self) -> str:
        """'det' or 'stoch' (MODEL_TYPES), the head's name on the command lines."""
        return "det" if self.head == "deterministic" else "stoch"

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    def flops_per_row_step(self, obs_dim: int, act_dim: int) -> int:
        """Multiply-adds x 2 of one member's forward pass for one (observation, action) row."""
        out = obs_dim * (2 if self.head == "gaussian" else 1)
        widths = [obs_dim + act_dim] + [self.hidden_units] * self.hidden_layers + [out]
        return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:]))


def _flag(name: str) -> str:
    """The command-line flag of a field (python -m warpmb.train), without the dashes."""
    return {"ensemble_size": "ensemble", "learning_rate": "lr", "input_noise": "noise",
            "multistep_horizon": "horizon"}.get(name, name).replace("_", "-")


def _m(head, layers, units, act, dt, lr, batch, horizon, noise) -> ModelConfig:
    return ModelConfig(head=head, hidden_layers=layers, hidden_units=units, activation=act, dt=dt,
                       learning_rate=lr, batch_size=batch, multistep_horizon=horizon, input_noise=noise)


_PAPER_MODEL: dict[tuple[str, str], ModelConfig] = {
    ("cartpole", "det"): _m("deterministic", 2, 128, "swish", 0.01, 5e-4, 256, 20, 0.0),
    ("cartpole", "stoch"): _m("gaussian", 3, 256, "relu", 0.01, 1e-4, 64, 1, 1e-3),
    ("finger", "det"): _m("deterministic", 4, 512, "swish", 0.01, 5e-4, 512, 5, 1e-2),
    ("finger", "stoch"): _m("gaussian", 2, 512, "elu", 0.01, 5e-4, 512, 1, 1e-3),
    ("ball_in_cup", "det"): _m("deterministic", 2, 512, "relu", 0.04, 5e-4, 128, 3, 5e-3),
    ("ball_in_cup", "stoch"): _m("gaussian", 3, 512, "swish", 0.04, 5e-4, 128, 1, 5e-2),
    ("walker", "det"): _m("deterministic", 3, 256, "swish", 0.01, 5e-4, 512, 5, 0.0),
    ("walker", "stoch"): _m("gaussian", 3, 512, "elu", 0.025, 1e-4, 128, 1, 5e-2),
    ("humanoid", "det"): _m("deterministic", 3, 512, "elu", 0.02, 1e-4, 256, 5, 1e-3),
    ("humanoid", "stoch"): _m("gaussian", 4, 512, "elu", 0.025, 1e-4, 128, 1, 1e-3),
}


def paper_model(domain: str, kind: str = "det") -> ModelConfig:
    """The paper's model and training settings for a domain; ``kind`` is 'det' or 'stoch'."""
    if kind not in MODEL_TYPES:
        raise ValueError(f"model type {kind!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
    if (domain, kind) not in _PAPER_MODEL:
        raise ValueError(f"no paper model settings for domain {domain!r}; known: {', '.join(_PAPER_MPC)}")
    return _PAPER_MODEL[(domain, kind)]


# --------------------------------------------------------------------------------------------------
# Training runs

DEFAULT_UPDATES = 100_000
"""Gradient updates when ``--updates`` is not given (the paper does not state its number)."""
DEFAULT_CHECKPOINT_EVERY = 1000
DEFAULT_LOG_EVERY = 100

MODEL_KEYS: dict[str, str] = {
    "hidden_layers": "hidden_layers", "hidden_units": "hidden_units", "activation": "activation", "dt": "dt",
    "learning_rate": "learning_rate", "batch_size": "batch_size", "horizon": "multistep_horizon",
    "ensemble_size": "ensemble_size", "input_noise": "input_noise", "s_min": "s_min", "s_max": "s_max",
    "std_param": "std_param",
}
"""A training run's settings are named flat: the keys of ``TrainConfig.to_dict`` (stored in checkpoints,
hashed into job ids), the overrides of ``paper_train_config`` and ``TrainConfig.replace``, the
experiments' ``train`` dicts and the command line. These flat names are ModelConfig fields (flat name ->
field); every other flat name is a TrainConfig field of the same name."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run: the task, the model (network and fitting hyperparameters) and what only the run
    decides; validated on construction (ValueError naming the command-line flag).

    Its settings are read and written flat (``to_dict``, ``replace``, ``paper_train_config``) under the
    names the command line and the stored settings hashes use (MODEL_KEYS maps the model's)."""

    task: str
    """Task name, one of warpmb.tasks.TASK_NAMES."""
    model: ModelConfig
    """The network, its time step and how it is fitted (learning rate, batch, loss horizon, noise)."""
    updates: int = DEFAULT_UPDATES
    """Total gradient updates."""
    schedule: bool = False
    """Grow the horizon linearly from 1 to H over the updates."""
    standardize: bool = False
    """det only: standardised derivative targets instead of the variance-normalised MSE."""
    seed: int = 0
    """Seeds the initialisation (seed) and the minibatch / noise stream (seed + a fixed offset)."""
    levels: tuple[int, ...] | None = None
    """Dataset levels trained on (None: all)."""
    nll_beta: float = 0.0
    """stoch only: beta of the beta-NLL, in [0, 1] (0: the paper's NLL)."""
    window_offsets: str = "all"
    """Where a training window may start when a model step spans m > 1 base steps of the data: 'all'
    (at every base step, the model step's action the mean of its m base actions) or 'first' (at
    multiples of m only: the data subsampled from offset 0, as runs before the option). Equal at m = 1."""
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    """Updates between checkpoints."""
    log_every: int = DEFAULT_LOG_EVERY
    """Updates per loss-history record (a divisor of checkpoint_every)."""

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; known tasks: {', '.join(TASK_NAMES)}")
        if not isinstance(self.model, ModelConfig):
            raise ValueError(f"model must be a ModelConfig, not {type(self.model).__name__}")
        for name in ("updates", "checkpoint_every", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--{_flag(name)} {v!r} is not allowed; it must be an integer >= 1")
        if not (isinstance(self.nll_beta, (int, float)) and not isinstance(self.nll_beta, bool)
                and 0 <= self.nll_beta <= 1):
            raise ValueError(f"--nll-beta {self.nll_beta!r} is not allowed; it must be a number in [0, 1]")
        if self.nll_beta and self.model_type != "stoch":
            raise ValueError(f"--nll-beta {self.nll_beta:g} applies to --model stoch only (the deterministic "
                             "head has no NLL)")
        if self.standardize and self.model_type != "det":
            raise ValueError("--standardize applies to --model det only (the Gaussian NLL is already in "
                             "standardised units)")
        if self.window_offsets not in WINDOW_OFFSETS:
            raise ValueError(f"--window-offsets {self.window_offsets!r} is not known; allowed: "
                             f"{', '.join(WINDOW_OFFSETS)}")
        if self.seed < 0:
            raise ValueError(f"--seed {self.seed} is not allowed; it must be >= 0")
        if self.checkpoint_every % self.log_every:
            raise ValueError(f"--checkpoint-every {self.checkpoint_every} must be a multiple of "
                             f"--log-every {self.log_every}")
        if self.levels is not None and (len(self.levels) == 0 or len(set(self.levels)) != len(self.levels)):
            raise ValueError(f"--levels {self.levels!r}: give distinct levels, e.g. 0,1,2")

    @property
    def model_type(self) -> str:
        """'det' or 'stoch'."""
        return self.model.model_type

    @property
    def head(self) -> str:
        return self.model.head

    # The model's fields the trainer and warpmb.jobs read most, by their flat names (the others: cfg.model.X).
    @property
    def dt(self) -> float:
        return self.model.dt

    @property
    def horizon(self) -> int:
        return self.model.multistep_horizon

    @property
    def ensemble_size(self) -> int:
        return self.model.ensemble_size

    @property
    def hidden_layers(self) -> int:
        return self.model.hidden_layers

    @property
    def hidden_units(self) -> int:
        return self.model.hidden_units

    def replace(self, **changes: Any) -> "TrainConfig":
        """A copy with ``changes`` by flat name (MODEL_KEYS for the model's fields), validated again."""
        model_changes, own = _split_flat(changes)
        model = own.pop("model", self.model)
        return dataclasses.replace(self, model=model.replace(**model_changes) if model_changes else model, **own)

    def to_dict(self) -> dict[str, Any]:
        """The settings as flat JSON values, as stored in checkpoints and hashed into settings hashes.

        Options added after results were stored are left out where they keep their old meaning, so those
        results' hashes and checkpoints stay valid: a zero nll_beta (the paper's NLL), std_param 'std', and
        window_offsets unless it is 'all' at a model step of m > 1 base steps of the task (at m = 1 both
        choices train on the same windows; 'first' is what every earlier run did).
        """
        m = self.model
        d: dict[str, Any] = dict(
            task=self.task, model_type=self.model_type, hidden_layers=m.hidden_layers, hidden_units=m.hidden_units,
            activation=m.activation, dt=m.dt, learning_rate=m.learning_rate, batch_size=m.batch_size,
            horizon=m.multistep_horizon, ensemble_size=m.ensemble_size, input_noise=m.input_noise,
            updates=self.updates, schedule=self.schedule, standardize=self.standardize, seed=self.seed,
            levels=None if self.levels is None else list(self.levels), s_min=m.s_min, s_max=m.s_max)
        if m.std_param != "std":
            d["std_param"] = m.std_param
        if self.nll_beta != 0:
            d["nll_beta"] = self.nll_beta
        if self.window_offsets == "all" and round(m.dt / get_task(self.task).base_dt) > 1:
            d["window_offsets"] = self.window_offsets
        d.update(checkpoint_every=self.checkpoint_every, log_every=self.log_every)
        return d

    def resume_settings(self) -> dict[str, Any]:
        """The settings a checkpoint must share with the command that continues it."""
        d = self.to_dict()
        for k in ("updates", "checkpoint_every"):
            d.pop(k)
        return d


def paper_train_config(task: str, model_type: str = "det", **overrides: Any) -> TrainConfig:
    """The paper's settings for ``task``'s domain and ``model_type`` ('det' or 'stoch'), with ``overrides``
    by flat name (as ``TrainConfig.replace``; None = keep the paper's)."""
    if task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASK_NAMES)}")
    if model_type not in MODEL_TYPES:
        raise ValueError(f"--model {model_type!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
    model_changes, own = _split_flat({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(task=task, model=paper_model(get_task(task).domain, model_type).replace(**model_changes),
                       **own)


def _split_flat(changes: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Flat settings -> (ModelConfig field changes, TrainConfig field changes); ValueError naming an unknown one."""
    own_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(changes) - own_fields - set(MODEL_KEYS))
    if unknown:
        known = sorted((own_fields - {"task", "model"}) | set(MODEL_KEYS))
        raise ValueError(f"unknown training setting(s) {', '.join(unknown)}; known: {', '.join(known)}")
    model = {MODEL_KEYS[k]: v for k, v in changes.items() if k in MODEL_KEYS}
    return model, {k: v for k, v in changes.items() if k not in MODEL_KEYS}
