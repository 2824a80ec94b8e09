"""Compiles (or loads from Warp's kernel cache) the kernels a run will need, outside any timing.

    python -m warpmb.warmup --device cuda                       # every task: true and learned models
    python -m warpmb.warmup --tasks walker-walk --models det

A fresh GPU machine compiles mujoco-warp's kernels in minutes and each fused learned-model rollout
variant (one per paper network) in 1-2 minutes; Warp caches them (``WARP_CACHE_PATH``, else its
default folder), so later runs on the same machine start at once.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from .backends.learned_warp import WarpEnsembleDynamics
from .backends.mujoco_warp import MujocoWarp
from .backends.protocol import StartStates
from .config import MODEL_TYPES, paper_planner
from .devices import resolve_device
from .ensemble import paper_ensemble
from .kernels.rollout import PRECISIONS, TileConfig
from .tasks import TASK_NAMES, get_task


def warm_up_true(task_name: str, device: torch.device) -> None:
    """Runs a one-world, one-step mujoco-warp rollout of the task (its CUDA graph is captured too)."""
    task = get_task(task_name)
    cfg = paper_planner(task.domain)
    dyn = MujocoWarp(task, cfg.plan_dt, device)
    env = task.make_env(0)
    env.reset()
    from .backends.true_model import get_start_state
    state, warm = get_start_state(env.physics.model.ptr, env.physics.data.ptr)
    obs = torch.as_tensor(task.observe_physics(env), dtype=torch.float32, device=device)[None]
    dyn.rollout(StartStates(obs, state[None], warm[None]), torch.zeros(1, 1, 1, task.act_dim, device=device))


def warm_up_learned(task_name: str, kind: str, device: torch.device, tiling: TileConfig | None = None,
                    n_envs: int = 5, precision: str | None = None) -> bool:
    """Compiles the fused rollout of the paper's ``kind`` network for the task, in ``tiling`` or the tiling
    "auto" picks for n_envs x the paper's particles (``precision``: see WarpEnsembleDynamics); returns
    whether it is tiled."""
    task = get_task(task_name)
    model = paper_ensemble(task_name, device, kind, seed=None)
    dyn = WarpEnsembleDynamics(model, task, tiling=tiling or "auto", precision=precision)
    return dyn.warm_up(n_envs, paper_planner(task.domain).n_particles)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.warmup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), help=f"default: all of {', '.join(TASK_NAMES)}")
    p.add_argument("--models", nargs="*", default=list(MODEL_TYPES),
                   help="learned networks: det, stoch (none: only mujoco-warp)")
    p.add_argument("--no-true", action="store_true", help="skip mujoco-warp")
    p.add_argument("--tiling", nargs="+", default=None, metavar="R,C,BD",
                   help="tile sizes rows,chunk,block_dim of the fused rollout, or auto: the one auto_tiling picks "
                        "for each of --envs (default: auto)")
    p.add_argument("--envs", nargs="+", type=int, default=[5],
                   help="batch sizes whose auto tiling to compile (default: 5, evaluate's batch)")
    p.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="matmul precision of the fused rollout (default: the tiling's, fp32 for auto)")
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
        for t in args.tasks:
            get_task(t)
        for k in args.models:
            if k not in MODEL_TYPES:
                raise ValueError(f"--models {k!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
        tilings = [None if x == "auto" else TileConfig.parse(x) for x in args.tiling] if args.tiling else [None]
        if min(args.envs) < 1:
            raise ValueError(f"--envs {args.envs} must be >= 1")
    except ValueError as e:
        p.error(str(e))
    for t in args.tasks:
        if not args.no_true:
            t0 = time.perf_counter()
            warm_up_true(t, device)
            print(f"{t:18s} true/mujoco-warp      {time.perf_counter() - t0:7.1f} s", file=sys.stderr)
        for k in args.models:
            for tl, b in [(tl, b) for tl in tilings for b in (args.envs if tl is None else [1])]:
                t0 = time.perf_counter()
                tiled = warm_up_learned(t, k, device, tl, b, args.precision)
                name = (str(tl) if tl else f"auto B={b}") + (f" {args.precision}" if args.precision else "")
                print(f"{t:18s} learned/warp {k:5s} {name:11s} {'tiled' if tiled else 'fallback':8s} "
                      f"{time.perf_counter() - t0:7.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
