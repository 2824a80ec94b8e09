"""True model on the GPU: mujoco-warp with one world per (environment, particle).

The whole horizon loop (reset every world to its start state, T * n physics steps with the plan's
controls, recording) is captured once in a CUDA graph per batch shape and replayed; inputs are
written in place into the captured arrays. On Warp's CPU device the same loop runs uncaptured.
"""

from __future__ import annotations

import mujoco
import torch

from ..tasks import Task
from .protocol import Rollout, StartStates
from .true_model import TrueModelBase, state_offsets


def _warp():
    import warp as wp

    from ..kernels import init_warp
    init_warp()  # warpmb's Warp settings (WARPMB_CUDA_OUTPUT) and an initialised runtime
    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    return wp


class MujocoWarp(TrueModelBase):
    """Rolls B x P sequences out in mujoco-warp (float32 physics), batched as B * P worlds.

    Args:
      nconmax: contacts allocated per world; njmax: constraint rows per world (mujoco-warp 4 sizes
        both per world). Default: the task's ``warp_sizes``, else mujoco-warp's own guess.
    """

    name = "mujoco-warp"

    def __init__(self, task: Task, plan_dt: float, device: torch.device | str = "cpu",
                 nconmax: int | None = None, njmax: int | None = None):
        super().__init__(task, plan_dt, device)
        wp = _warp()
        import mujoco_warp as mjw
        self._wp, self._mjw = wp, mjw
        self.wp_device = wp.get_device(str(self.device) if self.device.type == "cuda" else "cpu")
        self.model = task.model
        self.nconmax = nconmax or task.warp_sizes[0]
        self.njmax = njmax or task.warp_sizes[1]
        self._qpos_adr, self._qvel_adr = state_offsets(self.model)
        with wp.ScopedDevice(self.wp_device):
            self.m = mjw.put_model(self.model)
        self._shape: tuple[int, int] | None = None  # (nworld, T) of the allocated buffers
        self._graph = None

    # ------------------------------------------------------------------------------ buffers, loop
    def _allocate(self, nworld: int, t: int) -> None:
        wp, mjw = self._wp, self._mjw
        with wp.ScopedDevice(self.wp_device):
            mjd = mujoco.MjData(self.model)
            mujoco.mj_forward(self.model, mjd)
            self.d = mjw.put_data(self.model, mjd, nworld=nworld, nconmax=self.nconmax, njmax=self.njmax)
            z = lambda *shape: wp.zeros(shape, dtype=float)  # noqa: E731
            self.ctrl_in = z(t, nworld, self.nu)
            self.qpos0_in, self.qvel0_in = z(nworld, self.nq), z(nworld, self.nv)
            self.warm0_in, self.time0_in = z(nworld, self.nv), z(nworld)
            self.qpos_out, self.qvel_out = z(t, nworld, self.nq), z(t, nworld, self.nv)
            ns = max(self.ns, 1)  # Warp cannot index an empty axis; the torch views drop the padding
            self.sens_next_out, self.sens_this_out = z(t, nworld, ns), z(t, nworld, ns)
        tt = wp.to_torch
        self._t_in = dict(ctrl=tt(self.ctrl_in), qpos=tt(self.qpos0_in), qvel=tt(self.qvel0_in),
                          warm=tt(self.warm0_in), time=tt(self.time0_in))
        self._t_out = [tt(self.qpos_out), tt(self.qvel_out), tt(self.sens_next_out)[..., :self.ns],
                       tt(self.sens_this_out)[..., :self.ns]]
        self._shape = (nworld, t)
        self._graph = None
        if self.wp_device.is_cuda:
            self._stream = wp.Stream(self.wp_device)
            self._torch_stream = wp.stream_to_torch(self._stream)
            self._run()  # compile every kernel outside the capture
            with wp.ScopedStream(self._stream), wp.ScopedCapture() as capture:
                self._run()
            self._graph = capture.graph

    def _run(self) -> None:
        """The horizon loop: reset all worlds, step, record (captured on CUDA)."""
        wp, mjw, d, m = self._wp, self._mjw, self.d, self.m
        t, n = self._shape[1], self.substeps
        with wp.ScopedDevice(self.wp_device):
            wp.copy(d.qpos, self.qpos0_in)
            wp.copy(d.qvel, self.qvel0_in)
            wp.copy(d.qacc_warmstart, self.warm0_in)
            wp.copy(d.time, self.time0_in)
            for k in range(t):
                for s in range(n):
                    wp.copy(d.ctrl, self.ctrl_in[k])
                    mjw.step(m, d)
                    if s == 0 and k > 0 and self.ns:
                        wp.copy(self.sens_next_out[k - 1], d.sensordata)
                    if s == n - 1:
                        wp.copy(self.qpos_out[k], d.qpos)
                        wp.copy(self.qvel_out[k], d.qvel)
                        if self.ns:
                            wp.copy(self.sens_this_out[k], d.sensordata)
            if self.ns:
                mjw.step(m, d)  # one more step to read the sensors of the final state
                wp.copy(self.sens_next_out[t - 1], d.sensordata)

    # ------------------------------------------------------------------------------------ protocol
    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        b, p, t, a = actions.shape
        nworld = b * p
        if self._shape != (nworld, t):
            self._allocate(nworld, t)
        phys = torch.as_tensor(start.physics, dtype=torch.float32)
        qpos0 = phys[:, self._qpos_adr:self._qpos_adr + self.nq]
        qvel0 = phys[:, self._qvel_adr:self._qvel_adr + self.nv]
        inputs = dict(ctrl=actions.reshape(nworld, t, a).transpose(0, 1), qpos=qpos0.repeat_interleave(p, 0),
                      qvel=qvel0.repeat_interleave(p, 0), time=phys[:, 0].repeat_interleave(p, 0),
                      warm=torch.as_tensor(start.warmstart, dtype=torch.float32).repeat_interleave(p, 0))
        if self._graph is not None:
            current = torch.cuda.current_stream(self.device)
            self._torch_stream.wait_stream(current)
            with torch.cuda.stream(self._torch_stream):
                for k, v in inputs.items():
                    self._t_in[k].copy_(v, non_blocking=True)
            self._wp.capture_launch(self._graph, stream=self._stream)
            current.wait_stream(self._torch_stream)
        else:
            for k, v in inputs.items():
                self._t_in[k].copy_(v)
            self._run()
        # (T, B*P, n) -> (B, P, T, n)
        qpos, qvel, sn, st = (x.to(self.device).transpose(0, 1).reshape(b, p, t, -1) for x in self._t_out)
        return self.assemble(qpos, qvel, sn, st, actions, need_obs)
