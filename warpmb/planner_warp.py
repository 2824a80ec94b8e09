"""CEM planner on the device: the whole planning step as Warp launches, one CUDA graph on CUDA.

The same algorithm and public API as ``warpmb.planner.CEMPlanner`` (iCEM colored noise over control
points, clipping, interpolation to per-step actions, per-environment top-k elites, mean/std update
with momentum and a std floor, argmax or elite mean, all batched over B environments), but every
piece is a Warp kernel (kernels/cem.py) on buffers allocated once:

    init -> [sample (colored noise drawn in the kernel) -> advance seed -> interpolate -> rollout
             -> mask non-finite returns -> top-k -> track best -> mean/std update] x iterations
         -> select plan (warm start) -> interpolate the chosen plan

With a ``WarpEnsembleDynamics`` (all Warp) the rollout is ``kernels.rollout.ensemble_rollout`` on the
planner's buffers, and on CUDA (or with ``graph=True``) the whole step, all iterations included, is
captured in one graph: the first ``plan`` call per dynamics runs the launches eagerly (compiling what
is missing) and then records them; later calls copy the start observations into the captured buffer
and replay. The sampler's seed and the dynamics' noise seed are (1,) int32 device arrays advanced on
the device, so each replay draws fresh noise. Any other dynamics (torch, true model) runs the same
launches uncaptured, converting at the protocol boundary (zero-copy torch views of the actions; the
returned rewards are copied into the planner's buffer).

Differences from ``CEMPlanner``, by design: the exploration noise comes from Warp's counter-based RNG
(z[b, p, a, j] = randn(rand_init(seed, ((b P + p) A + a) m + j)), colored by
``colored_noise_matrix``), not from torch.Generator; ``set_normals`` injects the standard normals
for tests, which makes both planners choose the same plans (``CEMPlanner`` draws through
``colored_noise``, whose normals map through the same matrix).
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import torch
import warp as wp

from .backends.learned_warp import WarpEnsembleDynamics, check_precision_ran
from .backends.protocol import Dynamics, StartStates
from .colored_noise import colored_noise_matrix
from .config import PlannerConfig
from .kernels import cem, init_warp
from .kernels.rollout import allocate_rollout_workspace, ensemble_rollout
from .planner import PlanResult, check_plan_inputs, member_returns_of


@dataclasses.dataclass
class _WarpRollout:
    """What the all-Warp path keeps per dynamics: its workspace, start buffer and graph."""

    params: object
    workspace: object
    start: torch.Tensor
    start_wp: wp.array
    member_returns: torch.Tensor | None = None  # (E, B, P), allocated when the planner has a disagreement penalty
    member_returns_wp: wp.array | None = None
    graph: object | None = None


class WarpCEMPlanner:
    """Cross-entropy-method MPC with colored noise, batched over B envs, as Warp launches.

    Args:
      cfg: planner settings (as ``CEMPlanner``).
      act_low, act_high: (act_dim,) action bounds, low < high.
      n_envs: B.
      device: torch device of the buffers (Warp runs on the same device, on torch's current stream).
      seed: first value of the sampler's device seed (it advances by one per CEM iteration).
      graph: capture the planning step in a graph (all-Warp dynamics only); None: on CUDA only.
    """

    def __init__(self, cfg: PlannerConfig, act_low: np.ndarray, act_high: np.ndarray, n_envs: int,
                 device: torch.device | str = "cpu", seed: int = 0, *, graph: bool | None = None):
        if n_envs < 1:
            raise ValueError(f"n_envs={n_envs} must be >= 1")
        self.cfg = cfg
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        init_warp()  # wp.device_from_torch needs an initialised runtime
        self.wp_device = wp.device_from_torch(self.device)
        self.n_envs = n_envs
        self.graph = graph
        self.low = torch.as_tensor(act_low, dtype=torch.float32, device=self.device).contiguous()
        self.high = torch.as_tensor(act_high, dtype=torch.float32, device=self.device).contiguous()
        if self.low.shape != self.high.shape or self.low.ndim != 1 or not bool((self.low < self.high).all()):
            raise ValueError(f"action bounds low={act_low}, high={act_high} must be 1-D with low < high")
        self.act_dim = a = int(self.low.numel())
        b, p, k = n_envs, cfg.n_particles, cfg.n_elites
        n_cp, t = cfg.n_control_points, cfg.n_steps
        self.noise_map = colored_noise_matrix(n_cp, cfg.beta).to(device=self.device, dtype=torch.float32).contiguous()
        self.n_normals = int(self.noise_map.shape[1])
        z = lambda *shape: torch.zeros(shape, dtype=torch.float32, device=self.device)  # noqa: E731
        self._t = {
            "mean": z(b, n_cp, a),  # the plan (warm start); read at the start of plan, written at its end
            "shift_tmp": z(b, n_cp, a),
            "mean_w": z(b, n_cp, a),
            "std_w": z(b, n_cp, a),
            "cps": z(b, p, n_cp, a),
            "actions": z(b, p, t, a),
            "returns": z(b, p),
            "masked": z(b, p),
            "rewards": z(b, p, t),
            "elites": torch.zeros(b, k, dtype=torch.int32, device=self.device),
            "best_cp": z(b, n_cp, a),
            "best_ret": z(b),
            "best_rewards": z(b, t),
            "elite_ret": z(b),
            "n_diverged": torch.zeros(b, dtype=torch.int32, device=self.device),
            "chosen": z(b, 1, n_cp, a),
            "chosen_actions": z(b, 1, t, a),
            "expected": z(b),
            "seed": torch.tensor([seed], dtype=torch.int32, device=self.device),
            "placeholder": z(1, 1, 1, 1),
            "low": self.low,
            "high": self.high,
            "noise_map": self.noise_map,
        }
        self._w = {name: wp.from_torch(tensor) for name, tensor in self._t.items()}
        self._normals: torch.Tensor | None = None
        self._normals_wp: list[wp.array] = []
        self._rollouts: dict[int, _WarpRollout] = {}
        self._side_stream = None
        self.reset()

    # ------------------------------------------------------------------ public API (as CEMPlanner)
    @property
    def mean(self) -> torch.Tensor:
        """(B, n_cp, act_dim) the plan: a torch view of the device buffer (written by plan and shift)."""
        return self._t["mean"]

    @mean.setter
    def mean(self, value: torch.Tensor) -> None:
        self._t["mean"].copy_(torch.as_tensor(value, dtype=torch.float32, device=self.device).expand_as(self._t["mean"]))

    @property
    def std(self) -> torch.Tensor:
        """(B, n_cp, act_dim) the sampling std after the last iteration of the last plan (a view)."""
        return self._t["std_w"]

    @property
    def elites(self) -> torch.Tensor:
        """(B, n_elites) int32 particle indices of the last iteration's elites, best first (a view)."""
        return self._t["elites"]

    @property
    def seed(self) -> torch.Tensor:
        """(1,) int32 the sampler's device seed (advances by one per iteration; writable in place)."""
        return self._t["seed"]

    def reset(self) -> None:
        """Forgets the plan: the mean goes back to the centre of the action bounds."""
        self._t["mean"][:] = (self.low + self.high) / 2

    def shift(self, dt: float) -> None:
        """Moves the plan ``dt`` seconds forward in time (the tail holds the last control point)."""
        with self._stream():
            cem.shift_control_points(self._w["mean"], float(dt) / self.cfg.cp_dt, self._w["shift_tmp"])
            wp.copy(self._w["mean"], self._w["shift_tmp"])

    def set_normals(self, normals: torch.Tensor | None) -> None:
        """Test hook: use these standard normals instead of drawing them.

        Args:
          normals: (n_iterations, B, P, act_dim, m) with m = ``n_normals`` (= n_cp): iteration i's
            control points are clip(mean + std * noise_map @ normals[i, b, p, a]); None draws again.
        """
        cfg = self.cfg
        if normals is None:
            if self._normals is not None:
                self._normals, self._normals_wp = None, []
                self._drop_graphs()
            return
        shape = (cfg.n_iterations, self.n_envs, cfg.n_particles, self.act_dim, self.n_normals)
        if tuple(normals.shape) != shape:
            raise ValueError(f"normals must have shape {shape}, got {tuple(normals.shape)}")
        if self._normals is None:
            self._normals = torch.empty(shape, dtype=torch.float32, device=self.device)
            self._normals_wp = [wp.from_torch(self._normals[i]) for i in range(cfg.n_iterations)]
            self._drop_graphs()
        self._normals.copy_(normals)  # in place: a captured graph reads the same buffer

    @torch.no_grad()
    def plan(self, dynamics: Dynamics, start: StartStates) -> PlanResult:
        """One planning step for all B environments; updates the internal mean (the warm start)."""
        check_plan_inputs(self.cfg, self.n_envs, dynamics, start)
        if isinstance(dynamics, WarpEnsembleDynamics) and dynamics.device == self.device:
            self._plan_warp(dynamics, start)
        else:
            with self._stream():
                self._launch_step(lambda: self._rollout_protocol(dynamics, start))
        t = self._t
        return PlanResult(
            actions=t["chosen_actions"][:, 0].clone(),
            control_points=t["chosen"][:, 0].clone(),
            expected_return=t["expected"].clone(),
            expected_rewards=t["best_rewards"].clone(),
            n_diverged=t["n_diverged"].to(torch.long),
        )

    # ------------------------------------------------------------------ internals
    def _stream(self):
        if self.device.type == "cuda":
            return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.device)))
        return contextlib.nullcontext()

    def _drop_graphs(self) -> None:
        for entry in self._rollouts.values():
            entry.graph = None

    def _plan_warp(self, dyn: WarpEnsembleDynamics, start: StartStates) -> None:
        entry = self._rollouts.get(id(dyn))
        if entry is None or entry.params is not dyn._params:  # new dynamics, or refresh() rebound its views
            cfg = self.cfg
            tiling, path, _ = dyn.tiling_choice(self.n_envs, cfg.n_particles)
            ws = allocate_rollout_workspace(dyn._params, self.n_envs, cfg.n_particles, cfg.n_steps,
                                            dyn.member_mode, path, tiling)
            check_precision_ran(ws, dyn.precision)
            buf = torch.zeros(self.n_envs, dyn.model.obs_dim, dtype=torch.float32, device=self.device)
            entry = _WarpRollout(dyn._params, ws, buf, wp.from_torch(buf))
            if cfg.disagreement_penalty > 0:  # (check_plan_inputs refused member_mode 'random')
                entry.member_returns = torch.zeros(dyn._params.ensemble_size, self.n_envs, cfg.n_particles,
                                                   dtype=torch.float32, device=self.device)
                entry.member_returns_wp = wp.from_torch(entry.member_returns)
            self._rollouts[id(dyn)] = entry
        use_graph = self.graph if self.graph is not None else self.device.type == "cuda"
        if self.device.type != "cuda":
            self._step_warp(dyn, entry, start, use_graph, None)
            return
        # CUDA: a side stream (a graph cannot be captured on torch's legacy default stream), ordered
        # with torch's current stream on both sides.
        if self._side_stream is None:
            self._side_stream = torch.cuda.Stream(self.device)
        current = torch.cuda.current_stream(self.device)
        self._side_stream.wait_stream(current)
        with torch.cuda.stream(self._side_stream):
            self._step_warp(dyn, entry, start, use_graph, wp.stream_from_torch(self._side_stream))
        current.wait_stream(self._side_stream)

    def _step_warp(self, dyn, entry: _WarpRollout, start: StartStates, use_graph: bool, stream) -> None:
        entry.start.copy_(start.obs)  # in place: the graph reads this buffer
        with wp.ScopedStream(stream) if stream is not None else contextlib.nullcontext():
            if entry.graph is not None:
                wp.capture_launch(entry.graph)
                return
            rollout = lambda: self._rollout_warp(dyn, entry)  # noqa: E731
            self._launch_step(rollout)  # eagerly: compiles and loads every module the step launches
            if use_graph:  # then record the same launches (recording does not execute them)
                kwargs = {"stream": stream} if stream is not None else {"device": self.wp_device}
                with wp.ScopedCapture(force_module_load=False, **kwargs) as capture:
                    self._launch_step(rollout)
                entry.graph = capture.graph

    def _rollout_warp(self, dyn: WarpEnsembleDynamics, entry: _WarpRollout) -> None:
        w = self._w
        draws = dyn.member_mode == "random" or dyn.model.gaussian
        ensemble_rollout(entry.params, dyn.task.name, entry.start_wp, w["actions"], w["returns"], entry.workspace,
                         member_returns_out=entry.member_returns_wp, rewards_out=w["rewards"],
                         seed=dyn._seed_wp if draws else None)
        if entry.member_returns_wp is not None:
            cem.penalize_disagreement(entry.member_returns_wp, self.cfg.disagreement_penalty, w["returns"])
        dyn._last_tiled = entry.workspace.tiled
        if draws:  # as WarpEnsembleDynamics.rollout: one seed step per rollout, on the device
            cem.advance_seed(dyn._seed_wp)

    def _rollout_protocol(self, dynamics: Dynamics, start: StartStates) -> None:
        rollout = dynamics.rollout(start, self._t["actions"])
        self._t["rewards"].copy_(rollout.rewards)
        cem.sum_rewards(self._w["rewards"], self._w["returns"])
        if self.cfg.disagreement_penalty > 0:
            cem.penalize_disagreement(wp.from_torch(member_returns_of(rollout).contiguous()),
                                      self.cfg.disagreement_penalty, self._w["returns"])

    def _launch_step(self, rollout) -> None:
        """Every launch of one planning step (graph-safe: no host reads, no allocations)."""
        cfg, w, dev = self.cfg, self._w, self.wp_device
        b, n_cp, a = self.n_envs, cfg.n_control_points, self.act_dim
        wp.launch(cem._plan_init, dim=b, inputs=[w["mean"], float(cfg.sigma)],
                  outputs=[w["mean_w"], w["std_w"], w["best_cp"], w["best_ret"], w["best_rewards"], w["elite_ret"],
                           w["n_diverged"]], device=dev)
        for it in range(cfg.n_iterations):
            cem.sample_control_points(w["mean_w"], w["std_w"], w["noise_map"], w["seed"], w["low"], w["high"], w["cps"],
                                      include_mean=cfg.include_mean,
                                      normals=self._normals_wp[it] if self._normals_wp else None,
                                      placeholder=w["placeholder"])
            cem.advance_seed(w["seed"])
            cem.interpolate_control_points(w["cps"], w["low"], w["high"], cfg.cp_dt, cfg.plan_dt, w["actions"])
            rollout()
            cem.mask_returns(w["returns"], w["masked"], w["n_diverged"])
            cem.top_k_elites(w["masked"], w["elites"])
            wp.launch(cem._track_best, dim=b, inputs=[w["cps"], w["rewards"], w["masked"], w["elites"]],
                      outputs=[w["best_cp"], w["best_ret"], w["best_rewards"], w["elite_ret"]], device=dev)
            cem.update_mean_std(w["cps"], w["elites"], w["mean_w"], w["std_w"], cfg.momentum, cfg.std_floor,
                                w["mean_w"], w["std_w"])
        wp.launch(cem._select_plan, dim=(b, n_cp, a),
                  inputs=[w["best_cp"], w["best_ret"], w["mean_w"], w["elite_ret"], int(cfg.execute == "mean")],
                  outputs=[w["mean"], w["chosen"], w["expected"]], device=dev)
        cem.interpolate_control_points(w["chosen"], w["low"], w["high"], cfg.cp_dt, cfg.plan_dt, w["chosen_actions"])
