"""Learned-model dynamics on Warp: the fused rollout kernel (kernels/rollout.py) behind the protocol.

The same computation as ``learned.TorchEnsembleDynamics``: every one of the B x P action sequences
is rolled out from its environment's start observation with each ensemble member held fixed for the
whole horizon ("fixed", the paper's setting), or with one member drawn per sequence ("random"); the
task's reward is taken from the predicted observations and the per-step rewards are averaged over
members. The whole horizon runs in one tiled Warp launch when the network's block fits the device's
shared memory (by kernels.rollout.rollout_shared_bytes every paper network does, with the
default tiles, on an H100), else in the per-step
fallback; the kernels read the torch parameters zero-copy and run on torch's current stream.

Differences from the torch reference, by design:
- Noise (Gaussian head) and random member draws come from Warp's counter-based RNG, seeded by a
  (1,) int32 device tensor that advances by one after every rollout (so a captured graph draws fresh
  noise on every replay); they are not torch.Generator's numbers.
- A step whose predicted observation has a non-finite entry scores NaN, whatever the task's reward
  would make of it, so every diverged sequence has a NaN return (torch's finger reward maps a NaN
  hinge velocity to 0, for example).
- Random mode rolls each sequence out with its drawn member only, so member_returns is None there
  (the reference computes every member and picks one).
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch
import warp as wp

from ..ensemble import EnsembleMLP
from ..kernels.ensemble_mlp import params_from_torch
from ..kernels.rewards import check_task_arrays
from ..kernels.rollout import (
    MEMBER_MODES,
    PATHS,
    PRECISIONS,
    TileConfig,
    allocate_rollout_workspace,
    LOW_PRECISIONS,
    auto_tiling,
    ensemble_rollout,
    warm_up_rollout,
)
from ..tasks import Task
from .protocol import Rollout, StartStates


@dataclasses.dataclass
class _Buffers:
    """Per-(B, P, T, need_obs) workspace and outputs (torch tensors with Warp views)."""

    workspace: object
    returns: torch.Tensor
    member_returns: torch.Tensor | None
    rewards: torch.Tensor
    obs: torch.Tensor | None
    views: dict


def check_precision_ran(workspace, precision: str) -> None:
    """ValueError where a 16-bit ``precision`` was asked but the workspace runs the per-step fallback
    (fp32 only): the network's block does not fit the device at any tiling tried."""
    if precision in LOW_PRECISIONS and not workspace.tiled:
        raise ValueError(f"precision={precision!r}: this network's fused rollout does not fit the device in tiling "
                         f"{workspace.tiling}, and the per-step fallback computes in fp32 only; give a tiling that "
                         "fits (kernels.rollout.tilings_that_fit)")


class WarpEnsembleDynamics:
    """An ``EnsembleMLP`` behind the dynamics protocol, rolled out by fused Warp kernels.

    Args:
      model: the ensemble; its parameters must be contiguous float32 (they are shared zero-copy, so
        in-place training updates are seen; call ``refresh()`` after moving the model or rebinding
        a parameter).
      task: the task whose reward scores the predictions (its obs/act widths must match the model).
      member_mode: "fixed" (every sequence with every member, rewards averaged) or "random" (one
        member per sequence, drawn on the device from the seed).
      seed: first value of the device seed of the Gaussian head's noise and the random member draw.
      path: "auto" (tiled when it fits, else the per-step fallback), "tiled" (ValueError when the
        block does not fit the device's shared memory) or "fallback".
      tiling: tile sizes of the tiled path (each distinct TileConfig compiles its own module), or
        "auto": per batch shape, the fastest tiling (or the fallback, with path "auto") measured on
        this GPU (warpmb.tiling_table, for this network, precision and build), else
        kernels.rollout.auto_tiling's rule (on the CPU always TileConfig()); tiling_choice says which.
      precision: the tiled path's matmul precision, one of kernels.rollout.PRECISIONS
        (TileConfig.precision); None keeps a given TileConfig's and is fp32 with "auto".
    """

    name = "warp"

    def __init__(self, model: EnsembleMLP, task: Task, member_mode: str = "fixed", seed: int = 0, *,
                 path: str = "auto", tiling: TileConfig | str = "auto", precision: str | None = None):
        if member_mode not in MEMBER_MODES:
            raise ValueError(f"member_mode={member_mode!r} must be one of {MEMBER_MODES}")
        if path not in PATHS:
            raise ValueError(f"path={path!r} must be one of {PATHS}")
        if model.obs_dim != task.obs_dim or model.act_dim != task.act_dim:
            raise ValueError(f"model maps obs {model.obs_dim} / act {model.act_dim}, task {task.name} has "
                             f"obs {task.obs_dim} / act {task.act_dim}")
        if not (isinstance(tiling, TileConfig) or tiling == "auto"):
            raise ValueError(f"tiling={tiling!r} must be a TileConfig or 'auto'")
        if precision is not None and precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
        if precision is not None and isinstance(tiling, TileConfig):
            tiling = dataclasses.replace(tiling, precision=precision)
        self.precision = precision or (tiling.precision if isinstance(tiling, TileConfig) else "fp32")
        if self.precision in LOW_PRECISIONS and path == "fallback":
            raise ValueError(f"precision={self.precision!r} needs the tiled path: the per-step fallback computes in "
                             "fp32 only")
        check_task_arrays(task.name, model.obs_dim, model.act_dim)
        self.model, self.task, self.member_mode = model, task, member_mode
        self.path, self.tiling = path, tiling
        self.plan_dt = model.dt
        self.device = next(model.parameters()).device
        self._seed = torch.tensor([seed], dtype=torch.int32, device=self.device)
        self._buffers: dict[tuple[int, int, int, bool], _Buffers] = {}
        self._last_tiled: bool | None = None
        self.refresh()

    def reseed(self, seed: int) -> None:
        """Restarts the device seed of the noise and member draws at ``seed`` (see TorchEnsembleDynamics.reseed)."""
        self._seed.fill_(seed)

    def refresh(self) -> None:
        """Re-read the model's parameter views (after ``model.to(...)`` or rebinding a parameter)."""
        self._params = params_from_torch(self.model)
        self._seed_wp = wp.from_torch(self._seed)
        self._buffers.clear()

    def tiling_for(self, n_envs: int, n_particles: int) -> TileConfig:
        """The tile sizes a rollout of n_envs x n_particles sequences runs with."""
        return self.tiling_choice(n_envs, n_particles)[0]

    def tiling_choice(self, n_envs: int, n_particles: int) -> tuple[TileConfig, str, str]:
        """(tile sizes, path, source) of a rollout of n_envs x n_particles sequences: source "given"
        (a TileConfig), "table <file>" (measured on this GPU, warpmb.tiling_table) or "rule"
        (kernels.rollout.auto_tiling); path is self.path, or "fallback" where the table measured the
        fallback fastest."""
        if isinstance(self.tiling, TileConfig):
            return self.tiling, self.path, "given"
        per_member = n_envs * n_particles
        if self.member_mode == "random":
            per_member = -(-per_member // self.model.ensemble_size)
        if self.device.type == "cuda":
            picked = self._table_choice(per_member)
            if picked is not None:
                return picked
        return auto_tiling(self._params, per_member, self.precision), self.path, "rule"

    def _table_choice(self, per_member: int) -> tuple[TileConfig, str, str] | None:
        from ..devices import device_name
        from ..tiling_table import table_tiling
        picked = table_tiling(self._params, per_member, self.precision, device_name(self.device),
                              allow_fallback=self.path == "auto" and self.precision not in LOW_PRECISIONS)
        if picked is None:
            return None
        tiling, path, source = picked
        return tiling, (self.path if path == "auto" else path), source

    def warm_up(self, n_envs: int = 1, n_particles: int = 1) -> bool:
        """Compile or load the kernels of an n_envs x n_particles rollout now (outside any timed
        region); returns whether the tiled path runs. A first CUDA compile takes minutes per tiling;
        Warp's kernel cache keeps it."""
        tiling, path, _ = self.tiling_choice(n_envs, n_particles)
        return warm_up_rollout(self._params, self.task.name, path, tiling)

    @property
    def tiled(self) -> bool | None:
        """Whether the last rollout ran the tiled path (None before the first rollout)."""
        return self._last_tiled

    def _get_buffers(self, b: int, p: int, t: int, need_obs: bool) -> _Buffers:
        key = (b, p, t, need_obs)
        if key not in self._buffers:
            e, d = self.model.ensemble_size, self.model.obs_dim
            planes = e if self.member_mode == "fixed" else 1
            tiling, path, _ = self.tiling_choice(b, p)
            ws = allocate_rollout_workspace(self._params, b, p, t, self.member_mode, path, tiling)
            check_precision_ran(ws, self.precision)
            z = lambda *shape: torch.empty(shape, dtype=torch.float32, device=self.device)  # noqa: E731
            returns, rewards = z(b, p), z(b, p, t)
            member_returns = z(e, b, p) if self.member_mode == "fixed" else None
            obs = z(planes, b * p, t, d) if need_obs else None
            views = {
                "returns_out": wp.from_torch(returns),
                "rewards_out": wp.from_torch(rewards),
                "member_returns_out": wp.from_torch(member_returns) if member_returns is not None else None,
                "obs_out": wp.from_torch(obs) if obs is not None else None,
            }
            self._buffers[key] = _Buffers(ws, returns, member_returns, rewards, obs, views)
        return self._buffers[key]

    @torch.no_grad()
    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        """Predicted rewards (and observations) of B x P action sequences.

        Args:
          start: B start states (only ``obs``, (B, obs_dim), is used).
          actions: (B, P, T, act_dim) float32 on the model's device.
          need_obs: also return the predicted observations, (B, P, T, obs_dim): the member mean
            (fixed) or the sequence's member's (random), as the torch reference.

        Returns:
          Rollout with rewards (B, P, T), the member mean (fixed) or the sequence's member's (random),
          NaN from the first non-finite prediction on; member_returns (E, B, P) in fixed mode, None
          in random mode (only the drawn member rolls each sequence out).
        """
        if actions.ndim != 4 or actions.shape[-1] != self.model.act_dim:
            raise ValueError(f"actions must have shape (B, P, T, {self.model.act_dim}), got {tuple(actions.shape)}")
        b, p, t, _ = actions.shape
        if start.obs.shape != (b, self.model.obs_dim):
            raise ValueError(f"start.obs must have shape ({b}, {self.model.obs_dim}), got {tuple(start.obs.shape)}")
        acts = actions.to(device=self.device, dtype=torch.float32).contiguous()
        obs0 = start.obs.to(device=self.device, dtype=torch.float32).contiguous()
        buf = self._get_buffers(b, p, t, need_obs)
        draws = self.member_mode == "random" or self.model.gaussian
        stream = wp.stream_from_torch(torch.cuda.current_stream(self.device)) if self.device.type == "cuda" else None
        with wp.ScopedStream(stream) if stream is not None else contextlib.nullcontext():
            ensemble_rollout(
                self._params,
                self.task.name,
                wp.from_torch(obs0),
                wp.from_torch(acts),
                buf.views["returns_out"],
                buf.workspace,
                member_returns_out=buf.views["member_returns_out"],
                rewards_out=buf.views["rewards_out"],
                obs_out=buf.views["obs_out"],
                seed=self._seed_wp if draws else None,
            )
        self._last_tiled = buf.workspace.tiled
        if draws:
            self._seed.add_(1)  # on torch's stream, after the launches that read it
        obs = None
        if need_obs:
            o = buf.obs.reshape(-1, b, p, t, self.model.obs_dim)
            obs = o.mean(0) if self.member_mode == "fixed" else o[0].clone()
        member_returns = buf.member_returns.clone() if buf.member_returns is not None else None
        return Rollout(rewards=buf.rewards.clone(), obs=obs, member_returns=member_returns)
