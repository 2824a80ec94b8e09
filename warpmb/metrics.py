"""Model metrics: the multi-step MSE of open-loop predictions against recorded trajectories, and the
reward discrepancy of the plans (predicted minus obtained reward, the paper's Fig. 6).

The paper's MSE (Sec. 4.1, appendix): predicted vs observed trajectory of 0.5 s on the test split,
normalised by the data set variance. Here, for a model with time step dt and T = ceil(0.5 s / dt)
steps, every member e rolls out open loop from every start index t (or every ``stride``-th) of every
episode with the recorded actions, x^_0 = x_t, x^_{k+1} = x^_k + dt * f_e(x^_k, u_{t+k}) (the
Gaussian head's mean, no sampling), and

    MSE_e   = 1/(S T D) sum_{starts} sum_{k=1..T} sum_d (x^_{k,d} - x_{t+k,d})^2 / var[d]
    MSE     = 1/E sum_e MSE_e                      (the mean of the per-member MSEs)

with S starts and var the per-dimension data variance (pass the train split's, e.g. a checkpoint's
``info["obs_var"]``). The per-member mean is chosen (the paper does not say) because the planner
rolls every sequence out with one member held fixed; the MSE of the ensemble-mean trajectory would
score a prediction no rollout makes, and is lower whenever members disagree.

Non-finite predictions are not hidden: a member that diverges makes its MSE (and the mean) inf or
nan, and ``MultiStepMSE.n_nonfinite`` counts the rollouts that produced one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

STD_FLOOR = 1e-6
"""Smallest std (and STD_FLOOR^2 the smallest variance) used to normalise a data dimension."""


@dataclass
class MultiStepMSE:
    """The multi-step MSE and its parts (see the module docstring)."""

    mse: float
    """Mean over members of the per-member MSE; inf / nan when a prediction was not finite."""
    per_step: np.ndarray
    """(T,) normalised squared error at predicted step k = 1 ... T, mean over members, starts, dims."""
    per_member: np.ndarray
    """(E,) MSE of every member."""
    per_dim: np.ndarray
    """(D,) normalised squared error of every observation dimension, mean over members, starts and
    steps (``mse`` is its mean): shows which dimensions dominate the MSE, e.g. finger's touch sensors."""
    n_rollouts: int
    """E x S open-loop rollouts."""
    n_nonfinite: int
    """Rollouts with a non-finite prediction at some step."""
    n_starts: int
    horizon_steps: int
    """T."""
    dt: float
    """Model time step [s]; the horizon covered is T * dt."""

    @property
    def diverged(self) -> bool:
        return self.n_nonfinite > 0


def horizon_steps(horizon_s: float, dt: float) -> int:
    """T = ceil(horizon_s / dt) model steps (at least 1): 0.5 s at dt = 0.04 s is 13 steps (0.52 s)."""
    if not (math.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"horizon_s={horizon_s} must be a finite number > 0")
    return max(1, math.ceil(horizon_s / dt - 1e-9))


@torch.no_grad()
def multistep_mse_detail(model, episodes, base_dt: float, horizon_s: float = 0.5, obs_var=None, *,
                         stride: int = 1, chunk: int = 8192, start_mask=None) -> MultiStepMSE:
    """The multi-step MSE of ``model`` on ``episodes`` with its parts.

    Args:
      model: an EnsembleMLP (E members, time step model.dt, a multiple of base_dt).
      episodes: warpmb.data.Episodes at the base step: obs (N, K+1, D), actions (N, K, A).
      base_dt: seconds between consecutive observations of ``episodes``.
      horizon_s: predicted time [s]; T = ceil(horizon_s / model.dt) steps.
      obs_var: (D,) per-dimension variance to normalise by; None uses the variance of ``episodes``'
        observations. Values below STD_FLOOR^2 are raised to it.
      stride: use every stride-th start index of every episode.
      chunk: start indices evaluated together (memory bound).
      start_mask: a function of the episodes at the model step (warpmb.data.Episodes) returning an
        (N, K'+1) bool array: only starts where it is True count (e.g. the walker lying on the ground).

    Raises:
      ValueError: model.dt not a multiple of base_dt, episodes shorter than T model steps, bad shapes.
    """
    from .data import subsample

    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride={stride!r} must be an integer >= 1")
    dt = float(model.dt)
    m = round(dt / base_dt)
    if m < 1 or abs(m * base_dt - dt) > 1e-9 * max(1.0, dt):
        raise ValueError(f"model time step {dt} s is not a multiple of the data's base step {base_dt} s")
    n_steps = horizon_steps(horizon_s, dt)
    eps = subsample(episodes, base_dt, dt) if m > 1 else episodes
    obs, act = np.asarray(eps.obs), np.asarray(eps.actions)
    n_ep, k = act.shape[:2]
    if obs.shape[-1] != model.obs_dim or act.shape[-1] != model.act_dim:
        raise ValueError(f"episodes have obs {obs.shape[-1]} / act {act.shape[-1]} dims, the model "
                         f"{model.obs_dim} / {model.act_dim}")
    if k < n_steps:
        raise ValueError(f"a {horizon_s} s horizon is {n_steps} steps of {dt} s; the episodes have only {k}")
    if n_ep == 0:
        raise ValueError("no episodes to evaluate the multi-step MSE on (an empty test split?)")
    if obs_var is None:
        obs_var = obs.reshape(-1, obs.shape[-1]).astype(np.float64).var(0)
    obs_var = np.asarray(obs_var, dtype=np.float64)
    if obs_var.shape != (model.obs_dim,):
        raise ValueError(f"obs_var must have shape ({model.obs_dim},), got {obs_var.shape}")
    if not np.isfinite(obs_var).all():
        raise ValueError("obs_var has non-finite entries")
    obs_var = np.maximum(obs_var, STD_FLOOR ** 2)

    device = next(model.parameters()).device
    e = model.ensemble_size
    starts = np.arange(0, k - n_steps + 1, stride)
    pairs = np.stack(np.meshgrid(np.arange(n_ep), starts, indexing="ij"), -1).reshape(-1, 2)  # (S, 2)
    if start_mask is not None:
        keep = np.asarray(start_mask(eps), dtype=bool)
        pairs = pairs[keep[pairs[:, 0], pairs[:, 1]]]
        if len(pairs) == 0:
            raise ValueError("no start state of the episodes passes start_mask")
    inv_var = torch.tensor(1.0 / obs_var, dtype=torch.float64, device=device)
    obs_t = torch.tensor(obs, dtype=torch.float32, device=device)
    act_t = torch.tensor(act, dtype=torch.float32, device=device)
    sq = torch.zeros(e, n_steps, model.obs_dim, dtype=torch.float64, device=device)  # sums over starts
    nonfinite = 0
    steps = torch.arange(n_steps + 1, device=device)
    for lo in range(0, len(pairs), chunk):
        p = torch.as_tensor(pairs[lo:lo + chunk], device=device)
        t = p[:, 1:2] + steps  # (n, T+1)
        true = obs_t[p[:, :1], t]  # (n, T+1, D)
        a = act_t[p[:, :1], t[:, :-1]]  # (n, T, A)
        x = true[:, 0].expand(e, -1, -1)
        bad = torch.zeros(e, len(p), dtype=torch.bool, device=device)
        for s in range(n_steps):
            mean, _ = model(x, a[:, s].expand(e, -1, -1))
            x = x + dt * mean
            bad |= ~torch.isfinite(x).all(-1)
            sq[:, s] += ((x.double() - true[:, s + 1].double()).square() * inv_var).sum(dim=1)
        nonfinite += int(bad.sum())
    per_member_step_dim = (sq / len(pairs)).cpu().numpy()  # (E, T, D)
    per_member_step = per_member_step_dim.mean(2)  # (E, T)
    per_member = per_member_step.mean(1)
    return MultiStepMSE(mse=float(per_member.mean()), per_step=per_member_step.mean(0), per_member=per_member,
                        per_dim=per_member_step_dim.mean((0, 1)),
                        n_rollouts=e * len(pairs), n_nonfinite=nonfinite, n_starts=len(pairs),
                        horizon_steps=n_steps, dt=dt)


def multistep_mse(model, episodes, base_dt: float, horizon_s: float = 0.5, obs_var=None, *,
                  stride: int = 1, return_curve: bool = False):
    """The multi-step MSE (a float; inf or nan if a prediction diverged), see ``multistep_mse_detail``.

    With ``return_curve`` returns (mse, per_step (T,) array).
    """
    r = multistep_mse_detail(model, episodes, base_dt, horizon_s, obs_var, stride=stride)
    return (r.mse, r.per_step) if return_curve else r.mse


@dataclass
class PooledMSE:
    """The multi-step MSE of one model on several episode sets, normalised by one variance."""

    mse: float
    """Over every start of every part: the parts' MSEs weighted by their starts."""
    by_part: dict
    """name -> that part's MSE (the same normalisation)."""
    n_starts: dict
    """name -> the starts of that part (parts left out have none)."""
    left_out: dict
    """name -> why a part is not in the pool (e.g. its episodes are shorter than the horizon)."""


def pooled_variance(parts) -> np.ndarray:
    """(D,) variance of every observation of the episode sets ``parts`` (warpmb.data.Episodes) together."""
    obs = [np.asarray(p.obs, dtype=np.float64).reshape(-1, np.asarray(p.obs).shape[-1]) for p in parts]
    return np.concatenate(obs).var(0)


@torch.no_grad()
def pooled_multistep_mse(model, parts, base_dt: float, horizon_s: float = 0.5, obs_var=None, *,
                         start_mask=None) -> PooledMSE:
    """The multi-step MSE of ``model`` on each of the episode sets ``parts`` (name -> Episodes, e.g. the test
    splits of datasets collected by different agents) and on all of them pooled, every part normalised
    by the same ``obs_var`` (default: ``pooled_variance`` of all parts): unlike each model's own test
    split and training variance, one yardstick for models trained on different data. The parts may
    differ in episode length. A part without a start (episodes shorter than the horizon, or none
    passing ``start_mask``) is left out and named in ``left_out``.

    Raises:
      ValueError: no part has a start.
    """
    parts = dict(parts)
    if obs_var is None:
        obs_var = pooled_variance(parts.values())
    by_part, n_starts, left_out = {}, {}, {}
    for name, eps in parts.items():
        try:
            r = multistep_mse_detail(model, eps, base_dt, horizon_s, obs_var, start_mask=start_mask)
        except ValueError as e:
            left_out[name] = str(e)
            continue
        by_part[name], n_starts[name] = r.mse, r.n_starts
    if not by_part:
        raise ValueError("no part has a start for the multi-step MSE: "
                         + "; ".join(f"{k}: {v}" for k, v in left_out.items()))
    total = sum(n_starts.values())
    mse = float(sum(by_part[k] * n_starts[k] for k in by_part) / total)
    return PooledMSE(mse=mse, by_part=by_part, n_starts=n_starts, left_out=left_out)


def reward_discrepancy(predicted: list[tuple[int, np.ndarray]], rewards: np.ndarray, plan_dt: float,
                       control_dt: float) -> np.ndarray:
    """(n, B) predicted minus observed reward, one row per plan that the episode outlasted.

    predicted: (control step k of the plan, (B,) reward the plan predicts ``plan_dt`` s after it);
    rewards: (B, K) observed, rewards[:, j] at (j + 1) * control_dt. When plan_dt is not a multiple of
    control_dt (walker's stochastic model: 0.025 s against 0.01 s) the observed reward is interpolated
    linearly in time between the two control steps around plan_dt; a model step shorter than the
    control step is compared with the first control step's reward.
    """
    x = max(0.0, plan_dt / control_dt - 1.0)  # fractional index of the observed reward
    lo = int(math.floor(x + 1e-9))
    frac = x - lo if x - lo > 1e-9 else 0.0
    hi = lo + 1 if frac else lo  # the later of the two control steps (the same one when plan_dt fits)
    rows = [p - ((1.0 - frac) * rewards[:, k + lo] + frac * rewards[:, k + hi])
            for k, p in predicted if k + hi < rewards.shape[1]]
    return np.array(rows, dtype=np.float64).reshape(len(rows), rewards.shape[0])


def horizon_reward_discrepancy(predicted: list[tuple[int, np.ndarray]], rewards: np.ndarray, span_s: float,
                               control_dt: float) -> np.ndarray:
    """(n, B) predicted minus observed mean per-step reward over each plan's horizon.

    predicted: (control step k of the plan, (B,) its predicted mean per-step reward over ``span_s``
    seconds); rewards: (B, K) observed. The observed mean is over rewards[:, k : k + n] with
    n = round(span_s / control_dt); only the plans the episode outlasted by n steps count.
    """
    n = max(1, int(round(span_s / control_dt)))
    rows = [p - rewards[:, k:k + n].mean(1) for k, p in predicted if k + n <= rewards.shape[1]]
    return np.array(rows, dtype=np.float64).reshape(len(rows), rewards.shape[0])
