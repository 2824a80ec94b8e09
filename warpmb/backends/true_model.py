"""What the true-model backends share: substeps, the recording convention and obs/reward assembly.

Recording convention (the same for C MuJoCo and mujoco-warp). A plan of T steps of ``n`` physics
steps each runs ``T * n + 1`` physics steps (the last one only to read sensors; a model without
sensors skips it). After physics
step j, MuJoCo holds the state s_{j+1} and the sensors of s_j (``mj_step`` computes sensors before
it integrates). The observation after plan step k, at state s_m with m = (k + 1) n, therefore reads
qpos/qvel after step m - 1, position/velocity sensors after step m, and acceleration-stage sensors
(touch, forces) after step m - 1 -- which is what dm_control's observation holds after a step.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from ..tasks import Task
from .protocol import Rollout


class TrueModelBase:
    """Shared set-up of the true-model backends for one task and planning step."""

    name: str = ""

    def __init__(self, task: Task, plan_dt: float, device: torch.device | str):
        self.task = task
        self.plan_dt = float(plan_dt)
        self.substeps = task.substeps(plan_dt, "plan_dt")
        self.device = torch.device(device)
        m = task.model
        self.nq, self.nv, self.nu, self.ns = m.nq, m.nv, m.nu, m.nsensordata
        self._acc_mask = torch.as_tensor(task.acc_sensor_mask, device=self.device)

    def assemble(self, qpos: torch.Tensor, qvel: torch.Tensor, sens_next: torch.Tensor, sens_this: torch.Tensor,
                 actions: torch.Tensor, need_obs: bool) -> Rollout:
        """Observations and rewards from the recorded arrays.

        Args:
          qpos: (B, P, T, nq), qvel: (B, P, T, nv) after each plan step.
          sens_next: (B, P, T, nsensordata) recorded one physics step after each plan step.
          sens_this: (B, P, T, nsensordata) recorded at the last physics step of each plan step.
          actions: (B, P, T, act_dim).
        """
        sens = torch.where(self._acc_mask, sens_this, sens_next)
        obs = self.task.observation(qpos.float(), qvel.float(), sens.float())
        rewards = self.task.reward(obs, actions)
        return Rollout(rewards=rewards, obs=obs if need_obs else None)


def state_offsets(model: mujoco.MjModel) -> tuple[int, int]:
    """Offsets of qpos and qvel in a ``mjSTATE_FULLPHYSICS`` state vector."""
    s = mujoco.mjtState
    return (mujoco.mj_stateSize(model, s.mjSTATE_TIME),
            mujoco.mj_stateSize(model, s.mjSTATE_TIME | s.mjSTATE_QPOS))


def get_start_state(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(full-physics state (nstate,), qacc_warmstart (nv,)) of ``data``."""
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    return state, data.qacc_warmstart.copy()
