"""Learned-model dynamics in plain torch: the reference backend (eager, or under a CUDA graph).

Every one of the B x P action sequences is rolled out from its environment's start observation
with each ensemble member held fixed for the whole horizon (the paper's setting), the task's reward
is taken from the predicted observations, and the per-step rewards are averaged over members.
``member_mode="random"`` instead rolls each sequence out with one member drawn per sequence.
"""

from __future__ import annotations

import contextlib

import torch

from ..ensemble import LOW_PRECISION_DTYPES, EnsembleMLP, matmul_fp32_accumulate
from ..tasks import Task
from .protocol import Rollout, StartStates

MEMBER_MODES: tuple[str, ...] = ("fixed", "random")

PRECISIONS: tuple[str, ...] = ("fp32", "tf32", "fp16", "bf16")
"""Matmul precisions (the Warp rollout's kernels.rollout.PRECISIONS)."""


@contextlib.contextmanager
def torch_matmul_precision(precision: str):
    """torch's CUDA matmul flags for ``precision`` inside the block (they are process-wide): TF32 on
    for "tf32" only, and for every precision no reduced-precision (fp16/bf16) reductions, so that
    16-bit products accumulate in fp32 as the Warp rollout's do."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
    m = torch.backends.cuda.matmul
    prev = (m.allow_tf32, torch.backends.cudnn.allow_tf32, m.allow_fp16_reduced_precision_reduction,
            m.allow_bf16_reduced_precision_reduction)
    m.allow_tf32 = torch.backends.cudnn.allow_tf32 = precision == "tf32"
    m.allow_fp16_reduced_precision_reduction = m.allow_bf16_reduced_precision_reduction = False
    try:
        yield
    finally:
        (m.allow_tf32, torch.backends.cudnn.allow_tf32, m.allow_fp16_reduced_precision_reduction,
         m.allow_bf16_reduced_precision_reduction) = prev


class TorchEnsembleDynamics:
    """An ``EnsembleMLP`` behind the dynamics protocol, batched matmul over members.

    Args:
      member_mode: "fixed" (every sequence with every member, rewards averaged) or "random".
      cuda_graph: on CUDA, capture the horizon loop once per batch shape and replay it.
      compile: fuse each horizon step (network, reward, finiteness mask) with ``torch.compile``
        (inductor; one compile per batch shape, tens of seconds); with ``cuda_graph`` the compiled
        steps are captured too -- the strongest plain-torch baseline.
      seed: seeds the Gaussian head's noise and the random member draw.
      precision: "fp32" or "tf32" (the same computation: TF32 is torch's global
        ``torch.backends.cuda.matmul.allow_tf32``, the caller's to set), or "fp16"/"bf16": mixed
        precision, the matmul inputs rounded to 16 bits (the weights before every rollout, so
        training updates are seen) and multiplied with fp32 accumulation (EnsembleMLP.forward).
    """

    name = "torch"

    def __init__(self, model: EnsembleMLP, task: Task, *, member_mode: str = "fixed",
                 cuda_graph: bool = False, compile: bool = False, seed: int = 0, precision: str = "fp32"):
        if member_mode not in MEMBER_MODES:
            raise ValueError(f"member_mode={member_mode!r} must be one of {MEMBER_MODES}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
        if model.obs_dim != task.obs_dim or model.act_dim != task.act_dim:
            raise ValueError(f"model maps obs {model.obs_dim} / act {model.act_dim}, task {task.name} has "
                             f"obs {task.obs_dim} / act {task.act_dim}")
        self.model, self.task, self.member_mode = model, task, member_mode
        self.plan_dt = model.dt
        self.device = next(model.parameters()).device
        self.cuda_graph = bool(cuda_graph) and self.device.type == "cuda"
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self._graphs: dict[tuple[int, ...], tuple] = {}
        self.precision = precision
        self._low = None  # 16-bit weights, refreshed in place before every rollout
        if precision in LOW_PRECISION_DTYPES:
            self._low = model.low_precision_weights(precision)
            one = self._low[0][:1, :1, :1]
            matmul_fp32_accumulate(one, one)  # probe the fp32-output bmm once, eagerly (not while compiling)
        if compile and model.gaussian:
            raise ValueError("compile=True supports the deterministic head only (torch.compile cannot trace "
                             "the Gaussian head's seeded torch.randn(generator=...))")
        # One compiled function per instance shape; Dynamo allows a limited number of recompiles of
        # _one_step's code object per process (bench resets it between configurations).
        self._step = (torch.compile(self._one_step, fullgraph=True, dynamic=False) if compile
                      else self._one_step)

    def reseed(self, seed: int) -> None:
        """Restarts the Gaussian head's noise and the random member draw from ``seed`` (evaluate seeds
        each batch of episodes, so a resumed run draws what an uninterrupted one does)."""
        self.generator.manual_seed(seed)

    def _one_step(self, x: torch.Tensor, a: torch.Tensor, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (E, N, D), a (E, N, A) -> next x, reward (E, N) (NaN where the prediction is not finite)."""
        x = self.model.step(x, a, generator=generator, low_weights=self._low)
        r = self.task.reward(x, a)
        # a step whose prediction is not finite scores NaN (as the Warp kernels do), even where the
        # reward would not read the bad entry: divergence is counted, never hidden
        return x, torch.where(torch.isfinite(x).all(-1), r, torch.full_like(r, torch.nan))

    @torch.no_grad()
    def _horizon(self, obs0: torch.Tensor, actions: torch.Tensor, need_obs: bool, generator):
        """obs0 (E, N, D), actions (E, N, T, A) -> rewards (E, N, T), obs (E, N, T, D) or None."""
        x, rewards, traj = obs0, [], []
        for k in range(actions.shape[2]):
            x, r = self._step(x, actions[:, :, k], generator)
            rewards.append(r)
            if need_obs:
                traj.append(x)
        return torch.stack(rewards, -1), (torch.stack(traj, 2) if need_obs else None)

    def _graphed(self, obs0: torch.Tensor, actions: torch.Tensor, need_obs: bool):
        key = (*actions.shape, need_obs)
        if key not in self._graphs:
            s_obs, s_act = obs0.clone(), actions.clone()
            stream = torch.cuda.Stream(self.device)
            stream.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(stream):
                for _ in range(2):  # warm up the allocator and kernels outside the capture
                    self._horizon(s_obs, s_act, need_obs, None)
            torch.cuda.current_stream(self.device).wait_stream(stream)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                out = self._horizon(s_obs, s_act, need_obs, None)  # default generator: graph-safe
            self._graphs[key] = (graph, s_obs, s_act, out)
        graph, s_obs, s_act, out = self._graphs[key]
        s_obs.copy_(obs0)
        s_act.copy_(actions)
        graph.replay()
        return out

    @torch.no_grad()
    def rollout(self, start: StartStates, actions: torch.Tensor, *, need_obs: bool = False) -> Rollout:
        b, p, t, a = actions.shape
        e = self.model.ensemble_size
        if self._low is not None:
            for low, w in zip(self._low, self.model.weights):
                low.copy_(w)
        obs0 = start.obs.to(self.device).repeat_interleave(p, 0)[None].expand(e, -1, -1).contiguous()
        acts = actions.reshape(1, b * p, t, a).expand(e, -1, -1, -1).contiguous()
        if self.cuda_graph:
            rewards, obs = self._graphed(obs0, acts, need_obs)
        else:
            rewards, obs = self._horizon(obs0, acts, need_obs, self.generator)
        member_rewards = rewards.reshape(e, b, p, t)
        if self.member_mode == "fixed":
            r = member_rewards.mean(0)
            o = obs.reshape(e, b, p, t, -1).mean(0) if need_obs else None
        else:  # one member per sequence (all members are computed; the reference favours clarity)
            pick = torch.randint(e, (b, p), generator=self.generator, device=self.device)
            r = torch.gather(member_rewards, 0, pick[None, ..., None].expand(1, b, p, t))[0]
            o = None
            if need_obs:
                o = obs.reshape(e, b, p, t, -1)
                o = torch.gather(o, 0, pick[None, ..., None, None].expand(1, b, p, t, o.shape[-1]))[0]
        return Rollout(rewards=r, obs=o, member_returns=member_rewards.sum(-1))
