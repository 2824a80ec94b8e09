"""Shared test helpers: a dm_control environment advanced to a non-trivial state, its start state and
random actions."""

from __future__ import annotations

import numpy as np
import torch

from warpmb.episodes import step_physics
from warpmb.backends.protocol import StartStates
from warpmb.backends.true_model import get_start_state
from warpmb.tasks import Task


def advanced_env(task: Task, seed: int = 1, n_random_steps: int = 20):
    """dm_control env of ``task`` after a reset and ``n_random_steps`` uniformly random actions."""
    env = task.make_env(seed)
    env.reset()
    rng = np.random.default_rng(seed)
    lo, hi = task.action_bounds
    n = task.substeps(task.control_dt)
    dm_sub = round(env.control_timestep() / task.physics_dt)
    for _ in range(n_random_steps):
        step_physics(env, rng.uniform(lo, hi), n, dm_sub, 0, task)
    return env


def start_of(task: Task, envs, device="cpu") -> StartStates:
    phys, warm = zip(*(get_start_state(e.physics.model.ptr, e.physics.data.ptr) for e in envs))
    obs = np.stack([task.observe_physics(e) for e in envs])
    return StartStates(torch.tensor(obs, dtype=torch.float32, device=device), np.stack(phys), np.stack(warm))


def random_actions(task: Task, shape: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    """Uniform random actions of shape (*shape, act_dim), float32."""
    lo, hi = task.action_bounds
    rng = np.random.default_rng(seed)
    return torch.tensor(rng.uniform(lo, hi, (*shape, task.act_dim)), dtype=torch.float32)
