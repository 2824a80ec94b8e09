"""True model in MJX (MuJoCo's JAX port): the JAX peer of mujoco-warp, one jit-compiled function per batch shape.

Optional: jax and mujoco-mjx come with the ``peers`` extra (``pip install -e ".[peers]"``; on a GPU machine
a CUDA build of jax too, e.g. ``pip install "jax[cuda12]"``), and are imported only when an ``MjxRollout``
is built. mujoco-mjx must be the same version as mujoco. ``unavailable()`` says why it cannot run.

The rollout of B x P worlds is ``jax.vmap`` over the worlds of a ``lax.scan`` over the T plan steps, each
``substeps`` calls of ``mjx.step``; every world starts from its environment's full physics state
(``mjSTATE_FULLPHYSICS``: time, qpos, qvel, act, ...) and ``qacc_warmstart``. It records what
``true_model``'s convention asks for (qpos, qvel and sensors after each plan step, sensors one physics
step later), so rewards and observations are assembled exactly as for mujoco-c and mujoco-warp. MJX runs
in float32 unless JAX's x64 mode is on (``jax.config.update("jax_enable_x64", True)``).
"""

from __future__ import annotations

import copy
import os

import mujoco
import numpy as np
import torch

from ..tasks import Task
from .protocol import Rollout, StartStates
from .true_model import TrueModelBase

INSTALL = 'pip install -e ".[peers]"'
"""How to install what this backend needs (jax, mujoco-mjx)."""

DYNAMICS_NEUTRAL_FLAGS = (mujoco.mjtEnableBit.mjENBL_ENERGY,)
"""Enable flags MJX refuses that do not change the dynamics (cartpole's energy): cleared on MJX's copy."""


def unavailable(device: torch.device | str | None = None) -> str | None:
    """None when jax and a mujoco-mjx of mujoco's version import (and, for a CUDA ``device``, jax has a GPU),
    else why not (one line, with the fix). Sets XLA_PYTHON_CLIENT_PREALLOCATE=false unless set: JAX would
    otherwise take most of the GPU's memory from torch and Warp in the same process."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # (read when JAX first starts a backend)
    try:
        import jax  # noqa: F401
    except ImportError as e:
        return f"{e.name or 'jax'} is not importable ({INSTALL})"
    try:
        from mujoco import mjx  # noqa: F401
    except ImportError as e:  # `from mujoco import mjx` names mujoco itself when mujoco-mjx is not installed
        what = "mujoco-mjx" if e.name in (None, "mujoco", "mujoco.mjx") else f"{e.name} (needed by mujoco-mjx)"
        return f"{what} is not importable ({INSTALL})"
    from importlib import metadata
    try:
        version = metadata.version("mujoco-mjx")
    except metadata.PackageNotFoundError:  # e.g. a source checkout: nothing to compare
        version = mujoco.__version__
    if version != mujoco.__version__:
        return (f"mujoco-mjx {version} does not match mujoco {mujoco.__version__} "
                f"(pip install mujoco-mjx=={mujoco.__version__})")
    if device is not None and torch.device(device).type == "cuda":
        try:
            _jax_device(jax, torch.device(device))
        except (RuntimeError, IndexError) as e:
            return str(e).splitlines()[0]
    return None


def _import_mjx():
    """(jax, mujoco.mjx), or ImportError naming the install command."""
    why = unavailable()
    if why:
        raise ImportError(f"the mjx backend needs jax and mujoco-mjx: {why}")
    import jax
    from mujoco import mjx
    return jax, mjx


def _jax_device(jax, device: torch.device):
    """The JAX device of the torch device ``device`` (cpu, or cuda:N -> JAX's GPU N)."""
    if device.type == "cpu":
        return jax.devices("cpu")[0]
    try:
        gpus = jax.devices("gpu")
    except RuntimeError as e:
        raise RuntimeError(f"the mjx backend on {device} needs a CUDA build of jax "
                           f'(pip install "jax[cuda12]"): {e}') from None
    if (device.index or 0) >= len(gpus):
        raise RuntimeError(f"the mjx backend on {device}: jax sees {len(gpus)} GPU(s)")
    return gpus[device.index or 0]


class MjxRollout(TrueModelBase):
    """Rolls B x P sequences out in MJX (``impl="jax"``), batched as B * P vmapped worlds.

    Args:
      task: the task; MJX gets a copy of ``task.model`` without ``DYNAMICS_NEUTRAL_FLAGS``.
      plan_dt: seconds per plan step (a multiple of the physics step).
      device: the torch device of the actions and of what ``rollout`` returns; JAX computes on the same
        device (cuda:N: JAX's GPU N).
    """

    name = "mjx"

    def __init__(self, task: Task, plan_dt: float, device: torch.device | str = "cpu"):
        super().__init__(task, plan_dt, device)
        jax, mjx = _import_mjx()
        self._jax, self._mjx = jax, mjx
        self.jax_device = _jax_device(jax, self.device)
        model = copy.copy(task.model)
        for flag in DYNAMICS_NEUTRAL_FLAGS:
            model.opt.enableflags &= ~int(flag)
        self.model = model
        self.dtype = np.float64 if jax.config.jax_enable_x64 else np.float32
        self.precision = "fp64" if self.dtype == np.float64 else "fp32"
        self.mx = mjx.put_model(model, device=self.jax_device, impl="jax")
        self._d0 = mjx.make_data(self.mx, device=self.jax_device, impl="jax")
        self._fn = jax.jit(self._worlds)  # compiled on the first call of each (B * P, T) shape

    def _worlds(self, mx, d0, state0, warm0, ctrl):
        """The traced rollout of N worlds.

        Args:
          mx, d0: the MJX model and a template data.
          state0: (N, nstate) full-physics start states; warm0: (N, nv) their qacc_warmstart.
          ctrl: (N, T, nu) controls of each plan step.

        Returns:
          qpos (N, T, nq), qvel (N, T, nv) after each plan step; sensors (N, T, nsensordata) one physics
          step after it and at its last physics step (true_model's recording convention).
        """
        jax, mjx = self._jax, self._mjx
        lax, n, full = jax.lax, self.substeps, mujoco.mjtState.mjSTATE_FULLPHYSICS

        def world(state, warm, u_seq):
            d = mjx.set_state(mx, d0, state, full).replace(qacc_warmstart=warm)

            def plan_step(d, u):
                d = mjx.step(mx, d.replace(ctrl=u))
                first = d.sensordata  # sensors of the previous plan step's final state (pos/vel stage)
                if n > 1:  # (a loop of no steps would still trace and compile one)
                    d = lax.fori_loop(0, n - 1, lambda _, x: mjx.step(mx, x), d)
                return d, (d.qpos, d.qvel, first, d.sensordata)

            d, (qpos, qvel, first, last) = lax.scan(plan_step, d, u_seq)
            if self.ns:  # one more step (the last controls) to read the sensors of the final state
                final = mjx.step(mx, d).sensordata
                nxt = jax.numpy.concatenate([first[1:], final[None]], axis=0)
            else:
                nxt = first
            return qpos, qvel, nxt, last

        return jax.vmap(world)(state0, warm0, ctrl)

    def _to_jax(self, x: torch.Tensor | np.ndarray):
        """A jax array of ``x`` on ``jax_device`` in MJX's float type (DLPack on CUDA, numpy on the CPU)."""
        jnp = self._jax.numpy
        if isinstance(x, torch.Tensor) and x.is_cuda:
            x = x.detach().contiguous()
            torch.cuda.current_stream(x.device).synchronize()  # what torch queued is written before JAX reads
            return jnp.asarray(self._jax.dlpack.from_dlpack(x), dtype=self.dtype)
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        return self._jax.device_put(np.asarray(x, dtype=self.dtype), self.jax_device)

    def _to_torch(self, x) -> torch.Tensor:
        """A torch tensor on ``device`` of the (computed) jax array ``x``."""
        if self.device.type == "cuda":
            return torch.from_dlpack(x)
        return torch.from_numpy(np.array(x))

    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        """Rewards (B, P, T) (and observations (B, P, T, obs_dim)) of actions (B, P, T, act_dim)."""
        b, p, t, a = actions.shape
        state0 = self._to_jax(np.repeat(start.physics, p, axis=0))
        warm0 = self._to_jax(np.repeat(start.warmstart, p, axis=0))
        ctrl = self._to_jax(actions.reshape(b * p, t, a))
        out = self._fn(self.mx, self._d0, state0, warm0, ctrl)
        out = self._jax.block_until_ready(out)
        qpos, qvel, sn, st = (self._to_torch(x).reshape(b, p, t, x.shape[-1]) for x in out)
        return self.assemble(qpos, qvel, sn, st, actions.to(self.device), need_obs)
