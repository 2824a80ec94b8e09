"""Episodes in the real simulator: B dm_control environments stepped side by side by one policy.

Used by evaluation (the MPC agent) and data collection (random, noisy or planning policies). The
policy is called once per control step (``task.control_dt``) for all environments; the trajectory
is recorded every ``record_substeps`` physics steps (the whole control step by default).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from .progress import progress_bar
from .tasks import Task


@dataclass
class Trajectories:
    """B trajectories of K records. obs (B, K+1, D), actions (B, K, A) (applied during each record),
    rewards (B, K) (the task's dense reward), qpos (B, K+1, nq), qvel (B, K+1, nv), and dmc_rewards
    (B, n_control_steps): dm_control's own reward summed over each control step (read at dm_control's
    control step)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    dmc_rewards: np.ndarray


def step_physics(env, action: np.ndarray, n_substeps: int, dm_substeps: int, physics_step: int,
                 task: Task) -> tuple[int, float]:
    """Applies ``action`` for ``n_substeps`` physics steps of a dm_control env, as dm_control does.

    Returns:
      (physics steps taken so far, sum of dm_control's task reward read at its control step).
    """
    env.physics.set_control(action)
    dm_reward = 0.0
    for _ in range(n_substeps):
        env.physics.step()
        physics_step += 1
        if physics_step % dm_substeps == 0:
            dm_reward += task.dm_reward(env)
    return physics_step, dm_reward


def run_episodes(task: Task, envs: Sequence, policy: Callable[[Sequence], np.ndarray], n_steps: int, *,
                 record_substeps: int | None = None, progress: bool = True, desc: str = "") -> Trajectories:
    """Steps already-reset ``envs`` for ``n_steps`` control steps with ``policy(envs) -> (B, act_dim)``."""
    n_sub = task.substeps(task.control_dt, "control_dt")
    rec = n_sub if record_substeps is None else record_substeps
    if rec < 1 or n_sub % rec:
        raise ValueError(f"record_substeps={rec} must divide the {n_sub} physics steps of a control step")
    dm_sub = round(envs[0].control_timestep() / task.physics_dt)
    snap = lambda: (np.stack([task.observe_physics(e) for e in envs]),  # noqa: E731
                    np.stack([e.physics.data.qpos.copy() for e in envs]),
                    np.stack([e.physics.data.qvel.copy() for e in envs]))
    obs, qpos, qvel = (list(x) for x in zip(snap()))
    acts, rews, dmc = [], [], np.zeros((len(envs), n_steps))
    steps = [0] * len(envs)
    bar = progress_bar(range(n_steps), enabled=progress, desc=desc or task.name, unit="step", mininterval=2.0)
    for k in bar:
        a = np.asarray(policy(envs), dtype=np.float64)
        for _ in range(n_sub // rec):
            for j, env in enumerate(envs):
                steps[j], r = step_physics(env, a[j], rec, dm_sub, steps[j], task)
                dmc[j, k] += r
            o, qp, qv = snap()
            obs.append(o)
            qpos.append(qp)
            qvel.append(qv)
            acts.append(a)
            rews.append(task.reward(torch.as_tensor(o), torch.as_tensor(a)).numpy())
        if k % 50 == 0:
            bar.set_postfix(reward=f"{1000 * np.mean(rews):.0f}")
    st = lambda x: np.stack(x, 1)  # noqa: E731
    return Trajectories(st(obs), st(acts), st(rews), st(qpos), st(qvel), dmc)
