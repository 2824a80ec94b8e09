"""True model on the CPU: C MuJoCo's threaded ``mujoco.rollout`` (the fast CPU backend)."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from ..tasks import Task
from .protocol import Rollout, StartStates
from .true_model import TrueModelBase, state_offsets


def default_threads() -> int:
    """Every core this process may run on (its CPU affinity where the OS tells it, else the core count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


class MujocoCRollout(TrueModelBase):
    """Rolls B x P sequences out with C MuJoCo in ``nthread`` threads (float64 physics; default
    ``default_threads()``)."""

    name = "mujoco-c"

    def __init__(self, task: Task, plan_dt: float, device: torch.device | str = "cpu", nthread: int | None = None):
        super().__init__(task, plan_dt, device)
        self.nthread = nthread or default_threads()
        self.model = task.model
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._pool = mj_rollout.Rollout(nthread=self.nthread)
        self._qpos_adr, self._qvel_adr = state_offsets(self.model)

    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        b, p, t, a = actions.shape
        n = self.substeps
        ctrl = actions.detach().to("cpu", torch.float64).numpy().reshape(b * p, t, a)
        ctrl = np.repeat(ctrl, n, axis=1)
        if self.ns:
            ctrl = np.concatenate([ctrl, ctrl[:, -1:]], axis=1)  # one more step, to read the last sensors
        init = np.repeat(start.physics, p, axis=0)
        warm = np.repeat(start.warmstart, p, axis=0)
        state, sens = self._pool.rollout(self.model, self._datas, init, ctrl, initial_warmstart=warm)
        last = np.arange(t) * n + n - 1  # physics step that ends each plan step
        q = state[:, last]
        qpos = q[..., self._qpos_adr:self._qpos_adr + self.nq]
        qvel = q[..., self._qvel_adr:self._qvel_adr + self.nv]
        to = lambda x: torch.from_numpy(np.ascontiguousarray(x)).to(self.device).reshape(b, p, t, -1)  # noqa: E731
        return self.assemble(to(qpos), to(qvel), to(sens[:, np.minimum(last + 1, sens.shape[1] - 1)]),
                             to(sens[:, last]), actions, need_obs)
