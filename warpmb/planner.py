"""CEM model-predictive planner over linearly interpolated control points, batched over environments.

One call plans for B environments at once (B x P action sequences through one ``Dynamics.rollout``).
Usable on its own::

    planner = CEMPlanner(paper_planner("cartpole"), *task.action_bounds, n_envs=1)
    result = planner.plan(dynamics, start)      # result.actions: (1, T, act_dim)
    planner.shift(cfg.replan_interval)          # before the next replan
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .backends.protocol import Dynamics, Rollout, StartStates
from .colored_noise import colored_noise
from .config import PlannerConfig


def interpolation_matrix(times: np.ndarray, cp_dt: float, n_cp: int) -> torch.Tensor:
    """Linear-interpolation weights from control points at ``c * cp_dt`` to ``times``.

    Times past the last control point hold its value; negative times hold the first.
    Returns:
      (len(times), n_cp) float32; each row sums to 1.
    """
    w = np.zeros((len(times), n_cp), dtype=np.float64)
    u = np.clip(np.asarray(times, dtype=np.float64) / cp_dt, 0.0, n_cp - 1)
    lo = np.minimum(np.floor(u + 1e-9).astype(int), n_cp - 1)
    frac = np.where(lo < n_cp - 1, u - lo, 0.0)
    frac = np.clip(frac, 0.0, 1.0)
    rows = np.arange(len(times))
    w[rows, lo] += 1.0 - frac
    hi = np.minimum(lo + 1, n_cp - 1)
    w[rows, hi] += frac
    return torch.from_numpy(w.astype(np.float32))


def check_plan_inputs(cfg: PlannerConfig, n_envs: int, dynamics: Dynamics, start: StartStates) -> None:
    """The checks every planner makes before a planning step (ValueError naming the mismatch)."""
    if start.n_envs != n_envs:
        raise ValueError(f"start has {start.n_envs} environments, the planner was built for {n_envs}")
    if abs(dynamics.plan_dt - cfg.plan_dt) > 1e-9:
        raise ValueError(f"dynamics.plan_dt={dynamics.plan_dt} differs from the planner's plan_dt={cfg.plan_dt}")
    if cfg.disagreement_penalty > 0 and getattr(dynamics, "member_mode", "fixed") != "fixed":
        raise ValueError(NEEDS_MEMBER_RETURNS)  # one member per sequence has no spread to penalize


NEEDS_MEMBER_RETURNS = ("disagreement_penalty > 0 needs per-member returns: a learned ensemble rolled out "
                        "with member_mode 'fixed' (not the true model, not member_mode 'random')")


def member_returns_of(rollout: Rollout) -> torch.Tensor:
    """(E, B, P) the rollout's per-member returns, which a disagreement penalty needs; ValueError when
    the dynamics gave none (the true model)."""
    if rollout.member_returns is None:
        raise ValueError(NEEDS_MEMBER_RETURNS)
    return rollout.member_returns


@dataclass
class PlanResult:
    """The outcome of one planning step for B environments.

    Attributes:
      actions: (B, T, act_dim) the per-step actions of the chosen plan.
      control_points: (B, n_cp, act_dim) the chosen plan's control points.
      expected_return: (B,) the predicted return of the chosen plan (argmax) or the elites' mean return.
      expected_rewards: (B, T) the predicted per-step rewards of the best sampled sequence.
      n_diverged: (B,) sequences per environment whose predicted return was not finite (excluded
        from selection), over all iterations.
    """

    actions: torch.Tensor
    control_points: torch.Tensor
    expected_return: torch.Tensor
    expected_rewards: torch.Tensor
    n_diverged: torch.Tensor


class CEMPlanner:
    """Cross-entropy-method MPC with colored exploration noise (iCEM-style), batched over B envs."""

    def __init__(self, cfg: PlannerConfig, act_low: np.ndarray, act_high: np.ndarray, n_envs: int,
                 device: torch.device | str = "cpu", seed: int = 0):
        if n_envs < 1:
            raise ValueError(f"n_envs={n_envs} must be >= 1")
        self.cfg = cfg
        self.device = torch.device(device)
        self.n_envs = n_envs
        self.low = torch.as_tensor(act_low, dtype=torch.float32, device=self.device)
        self.high = torch.as_tensor(act_high, dtype=torch.float32, device=self.device)
        if self.low.shape != self.high.shape or self.low.ndim != 1 or not bool((self.low < self.high).all()):
            raise ValueError(f"action bounds low={act_low}, high={act_high} must be 1-D with low < high")
        self.act_dim = int(self.low.numel())
        n_cp, n_steps = cfg.n_control_points, cfg.n_steps
        self.interp = interpolation_matrix(np.arange(n_steps) * cfg.plan_dt, cfg.cp_dt, n_cp).to(self.device)
        self._shift_cache: dict[float, torch.Tensor] = {}
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.mean = torch.empty(n_envs, n_cp, self.act_dim, device=self.device)
        self.reset()

    def reset(self) -> None:
        """Forgets the plan: the mean goes back to the centre of the action bounds."""
        self.mean[:] = (self.low + self.high) / 2

    def shift(self, dt: float) -> None:
        """Moves the plan ``dt`` seconds forward in time (the tail holds the last control point)."""
        if dt not in self._shift_cache:
            n_cp = self.cfg.n_control_points
            times = np.arange(n_cp) * self.cfg.cp_dt + dt
            self._shift_cache[dt] = interpolation_matrix(times, self.cfg.cp_dt, n_cp).to(self.device)
        self.mean = torch.einsum("dc,bca->bda", self._shift_cache[dt], self.mean)

    def sample(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """Samples control points around ``mean``, clipped to the bounds.

        Args:
          mean, std: (B, n_cp, act_dim).
        Returns:
          (B, P, n_cp, act_dim).
        """
        b, n_cp, a = mean.shape
        noise = colored_noise((b, self.cfg.n_particles, a, n_cp), self.cfg.beta,
                              generator=self.generator, device=self.device).transpose(-1, -2)
        cps = mean[:, None] + std[:, None] * noise
        if self.cfg.include_mean:
            cps[:, 0] = mean
        return torch.maximum(torch.minimum(cps, self.high), self.low)

    def to_actions(self, control_points: torch.Tensor) -> torch.Tensor:
        """(..., n_cp, act_dim) control points -> (..., T, act_dim) per-step actions."""
        return torch.einsum("tc,...ca->...ta", self.interp, control_points)

    @torch.no_grad()
    def plan(self, dynamics: Dynamics, start: StartStates) -> PlanResult:
        """One planning step for all B environments; updates the internal mean (the warm start)."""
        cfg = self.cfg
        check_plan_inputs(cfg, self.n_envs, dynamics, start)
        mean = self.mean
        std = torch.full_like(mean, cfg.sigma)
        envs = torch.arange(self.n_envs, device=self.device)
        best_cp = mean.clone()
        best_ret = torch.full((self.n_envs,), -torch.inf, device=self.device)
        best_rewards = torch.full((self.n_envs, cfg.n_steps), torch.nan, device=self.device)
        n_diverged = torch.zeros(self.n_envs, dtype=torch.long, device=self.device)
        elite_ret = best_ret
        for _ in range(cfg.n_iterations):
            cps = self.sample(mean, std)
            rollout = dynamics.rollout(start, self.to_actions(cps))
            rewards = rollout.rewards  # (B, P, T)
            returns = rewards.sum(-1)
            if cfg.disagreement_penalty > 0:
                returns = returns - cfg.disagreement_penalty * member_returns_of(rollout).std(0, unbiased=False)
            finite = torch.isfinite(returns)
            n_diverged += (~finite).sum(1)
            returns = torch.where(finite, returns, torch.full_like(returns, -torch.inf))
            top_ret, top_idx = torch.topk(returns, cfg.n_elites, dim=1)  # (B, K)
            elites = cps[envs[:, None], top_idx]  # (B, K, n_cp, A)
            improved = top_ret[:, 0] > best_ret
            best_cp[improved] = elites[improved, 0]
            best_rewards[improved] = rewards[envs, top_idx[:, 0]][improved]
            best_ret = torch.where(improved, top_ret[:, 0], best_ret)
            elite_ret = top_ret.mean(1)
            a = cfg.momentum
            mean = a * mean + (1 - a) * elites.mean(1)
            std = torch.clamp(a * std + (1 - a) * elites.std(1, unbiased=False), min=cfg.std_floor)
        if cfg.execute == "argmax":
            chosen, expected = best_cp, best_ret
        else:
            chosen, expected = mean, elite_ret
        self.mean = chosen.clone()
        return PlanResult(self.to_actions(chosen), chosen, expected, best_rewards, n_diverged)
