"""The one dynamics protocol the planner knows; every backend (true or learned) implements it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@dataclass
class StartStates:
    """The B start states of a planning step, in every form a backend may need.

    Attributes:
      obs: (B, obs_dim) float32 observations on the planner's device (learned models).
      physics: (B, nstate) float64 MuJoCo full-physics states (``mjSTATE_FULLPHYSICS``; true models).
      warmstart: (B, nv) float64 ``qacc_warmstart`` of the same states (true models).
    """

    obs: torch.Tensor
    physics: np.ndarray
    warmstart: np.ndarray

    @property
    def n_envs(self) -> int:
        return int(self.obs.shape[0])


@dataclass
class Rollout:
    """What a backend predicts for B x P action sequences over T planning steps.

    Attributes:
      rewards: (B, P, T) float32 reward of each step (``task.reward(obs_after_step, action)``).
      obs: (B, P, T, obs_dim) float32 observation after each step (the members' mean for an
        ensemble), or None if not requested.
      member_returns: (E, B, P) return of every sequence under each ensemble member (learned
        ensembles; for disagreement and reward discrepancy), else None.
    """

    rewards: torch.Tensor
    obs: torch.Tensor | None = None
    member_returns: torch.Tensor | None = None


@runtime_checkable
class Dynamics(Protocol):
    """Predicts rewards (and observations) of action sequences from start states."""

    plan_dt: float
    """Seconds per planned step (the model's time step)."""

    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        """Rolls every sequence out from its environment's start state.

        Args:
          start: B start states.
          actions: (B, P, T, act_dim) float32, on the planner's device.
          need_obs: also return the predicted observations.
        """
        ...
