"""Dynamics backends behind one protocol (``protocol.Dynamics``): true models here, learned models later."""

from __future__ import annotations

import torch

from ..tasks import Task
from .protocol import Dynamics, Rollout, StartStates

TRUE_BACKENDS: tuple[str, ...] = ("mujoco-warp", "mujoco-c")
"""The true models the pipeline plans with (collect, evaluate, ablate)."""
PEER_BACKENDS: tuple[str, ...] = ("mjx",)
"""True models for the planning benchmark only (``bench``'s ``true/mjx``): MJX, MuJoCo's JAX port, an
optional extra (``pip install -e ".[peers]"``, backends/mjx.py)."""


def default_true_backend(device: torch.device | str) -> str:
    """mujoco-warp on the GPU; C MuJoCo's rollout on the CPU (it is the faster CPU path)."""
    return "mujoco-warp" if torch.device(device).type == "cuda" else "mujoco-c"


def make_true_dynamics(backend: str, task: Task, plan_dt: float, device: torch.device | str,
                       nthread: int | None = None) -> Dynamics:
    """The true-model backend ``backend`` (one of ``TRUE_BACKENDS`` or ``PEER_BACKENDS``) for ``task`` at step
    ``plan_dt``; ``nthread``: mujoco-c's threads (default: every core this process may use).

    Raises ImportError (naming the install command) for "mjx" without jax and mujoco-mjx."""
    if backend == "mujoco-c":
        from .mujoco_c import MujocoCRollout
        return MujocoCRollout(task, plan_dt, device, nthread=nthread)
    if backend == "mujoco-warp":
        from .mujoco_warp import MujocoWarp
        return MujocoWarp(task, plan_dt, device)
    if backend == "mjx":
        from .mjx import MjxRollout
        return MjxRollout(task, plan_dt, device)
    raise ValueError(f"unknown backend {backend!r}; known: {', '.join(TRUE_BACKENDS + PEER_BACKENDS)}")


LEARNED_IMPLS: tuple[str, ...] = ("warp-graph", "warp", "torch", "torch-graph")
"""warp-graph: the whole planning step as Warp launches (warpmb.planner_warp, one CUDA graph on the GPU);
warp: the fused Warp rollout under the torch CEM; torch / torch-graph: the torch reference, eager or with
the horizon loop under a CUDA graph."""


def make_learned_dynamics(model, task: Task, impl: str = "warp", member_mode: str = "fixed", seed: int = 0,
                          precision: str = "fp32") -> Dynamics:
    """A learned ensemble behind the protocol: the fused Warp kernels, or torch (eager / CUDA graph).

    ``precision`` (kernels.rollout.PRECISIONS) is the matmuls': "fp16"/"bf16" mixed precision in both;
    "tf32" gives the Warp rollout TF32 matmuls, torch's follow ``torch.backends.cuda.matmul.allow_tf32``,
    which the caller sets (learned.torch_matmul_precision; it is process-wide)."""
    if impl in ("warp", "warp-graph"):  # warp-graph differs in the planner (MPCAgent(warp_planner=True))
        from .learned_warp import WarpEnsembleDynamics
        return WarpEnsembleDynamics(model, task, member_mode=member_mode, seed=seed, precision=precision)
    if impl in ("torch", "torch-graph"):
        from .learned import TorchEnsembleDynamics
        return TorchEnsembleDynamics(model, task, member_mode=member_mode, cuda_graph=impl == "torch-graph", seed=seed,
                                     precision=precision)
    raise ValueError(f"unknown learned-model implementation {impl!r}; known: {', '.join(LEARNED_IMPLS)}")


__all__ = ["Dynamics", "Rollout", "StartStates", "TRUE_BACKENDS", "PEER_BACKENDS", "LEARNED_IMPLS",
           "default_true_backend", "make_true_dynamics", "make_learned_dynamics"]
