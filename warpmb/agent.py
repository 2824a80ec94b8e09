"""The MPC agent: a CEM planner, a dynamics backend and the replan schedule, for B environments.

It acts in plain dm_control environments (one per batch entry)::

    task = get_task("cartpole-swingup")
    agent = MPCAgent.true_model(task, n_envs=1, device="cpu")
    env = suite.load("cartpole", "swingup")
    ts = env.reset()
    while not ts.last():
        ts = env.step(agent.act([env], dt=env.control_timestep())[0])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from .backends import Dynamics, StartStates, default_true_backend, make_true_dynamics
from .backends.true_model import get_start_state
from .config import PlannerConfig, paper_planner
from .planner import CEMPlanner, PlanResult
from .tasks import Task

_EPS = 1e-9


class MPCAgent:
    """Replans every ``cfg.replan_interval`` seconds and executes the chosen plan in between."""

    def __init__(self, task: Task, cfg: PlannerConfig, dynamics: Dynamics, n_envs: int,
                 device: torch.device | str = "cpu", seed: int = 0, warp_planner: bool = False):
        self.task, self.cfg, self.dynamics = task, cfg, dynamics
        self.device = torch.device(device)
        if warp_planner:  # sampling and elite updates as Warp launches (one CUDA graph with Warp dynamics)
            from .planner_warp import WarpCEMPlanner
            self.planner = WarpCEMPlanner(cfg, *task.action_bounds, n_envs=n_envs, device=self.device, seed=seed)
        else:
            self.planner = CEMPlanner(cfg, *task.action_bounds, n_envs=n_envs, device=self.device, seed=seed)
        self.last_plan: PlanResult | None = None
        self.reset()

    @classmethod
    def true_model(cls, task: Task, n_envs: int = 1, device: torch.device | str = "cpu",
                   backend: str | None = None, cfg: PlannerConfig | None = None, seed: int = 0) -> "MPCAgent":
        """An agent that plans with the true simulator (``backend`` defaults to the device's best)."""
        cfg = cfg or paper_planner(task.domain)
        dyn = make_true_dynamics(backend or default_true_backend(device), task, cfg.plan_dt, device)
        return cls(task, cfg, dyn, n_envs, device, seed)

    @property
    def n_envs(self) -> int:
        return self.planner.n_envs

    def reset(self) -> None:
        """Starts new episodes: forgets the plan and the clock."""
        self.planner.reset()
        self.last_plan = None
        self._since_plan = 0.0
        self.n_plans = 0
        self.n_diverged = np.zeros(self.n_envs, dtype=np.int64)  # (B,) non-finite predicted returns so far

    def start_states(self, envs: Sequence) -> StartStates:
        """The planning start states of dm_control environments (one per batch entry)."""
        if len(envs) != self.n_envs:
            raise ValueError(f"got {len(envs)} environments, the agent was built for n_envs={self.n_envs}")
        phys, warm = zip(*(get_start_state(e.physics.model.ptr, e.physics.data.ptr) for e in envs))
        obs = np.stack([self.task.observe_physics(e) for e in envs])
        return StartStates(obs=torch.as_tensor(obs, dtype=torch.float32, device=self.device),
                           physics=np.stack(phys), warmstart=np.stack(warm))

    def act(self, envs: Sequence, dt: float) -> np.ndarray:
        """Actions (B, act_dim) for the next ``dt`` seconds, replanning when the interval has passed."""
        if self.last_plan is None or self._since_plan >= self.cfg.replan_interval - _EPS:
            if self.last_plan is not None:
                self.planner.shift(self._since_plan)
            self.last_plan = self.planner.plan(self.dynamics, self.start_states(envs))
            self._since_plan = 0.0
            self.n_plans += 1
            self.n_diverged += self.last_plan.n_diverged.cpu().numpy()
        a = held_action(self.last_plan.actions, self._since_plan, dt, self.cfg.plan_dt)
        self._since_plan += dt
        return a.cpu().numpy().astype(np.float64)


def held_action(actions: torch.Tensor, t0: float, dt: float, plan_dt: float) -> torch.Tensor:
    """The one action (B, A) to hold over [t0, t0 + dt) of a plan of (B, T, A) steps of ``plan_dt`` s.

    The time-weighted mean of the plan steps that the interval overlaps: the plan's own step when it
    covers the interval, the mean of several when the model step is finer than the control step (as
    ``warpmb.data.subsample`` labels a coarse step with the mean of its actions). Past the plan's end,
    its last step.
    """
    n = actions.shape[1]
    j0 = min(int(t0 / plan_dt + _EPS), n - 1)
    j1 = min(max(j0 + 1, math.ceil((t0 + dt) / plan_dt - _EPS)), n)
    if j1 - j0 == 1:
        return actions[:, j0]
    w = torch.tensor([max(0.0, min((j + 1) * plan_dt, t0 + dt) - max(j * plan_dt, t0)) for j in range(j0, j1)],
                     dtype=actions.dtype, device=actions.device)
    return torch.einsum("j,bja->ba", w / w.sum(), actions[:, j0:j1])


__all__ = ["MPCAgent", "held_action"]
