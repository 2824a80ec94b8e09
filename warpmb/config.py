"""Planner configuration and the paper's per-task MPC settings (appendix table), in one place."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .storage import settings_dict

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


def paper_planner(domain: str) -> PlannerConfig:
    """The paper's MPC settings for a dm_control domain (cartpole, finger, ball_in_cup, walker, humanoid)."""
    if domain not in _PAPER_MPC:
        raise ValueError(f"no paper MPC settings for domain {domain!r}; known: {', '.join(_PAPER_MPC)}")
    return _PAPER_MPC[domain]


MODEL_TYPES = ("det", "stoch")


@dataclass(frozen=True)
class ModelConfig:
    """A learned dynamics model and how the paper trained it (appendix hyperparameter table)."""

    head: str
    """'deterministic' or 'gaussian'."""
    hidden_layers: int
    hidden_units: int
    activation: str
    """'swish', 'relu' or 'elu'."""
    dt: float
    """Model time step [s]."""
    learning_rate: float
    batch_size: int
    multistep_horizon: int
    """Steps of the multi-step loss (1 = the 1-step loss)."""
    ensemble_size: int = 5
    input_noise: float = 0.0
    """lambda of the input noise lambda * L_D * omega."""

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    def flops_per_row_step(self, obs_dim: int, act_dim: int) -> int:
        """Multiply-adds x 2 of one member's forward pass for one (observation, action) row."""
        out = obs_dim * (2 if self.head == "gaussian" else 1)
        widths = [obs_dim + act_dim] + [self.hidden_units] * self.hidden_layers + [out]
        return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:]))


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
