"""Compiles (or loads from Warp's kernel cache) the kernels a run will need, outside any timing; or,
with ``--aot``, compiles them for a GPU ahead of time, on a machine without one.

    python -m warpmb.warmup --device cuda                       # every task: true and learned models
    python -m warpmb.warmup --tasks walker-walk --models det
    python -m warpmb.warmup --aot DIR --tasks walker-walk --models det --envs 1 16 64 --precision fp32 tf32

A fresh GPU machine compiles mujoco-warp's kernels in minutes and each fused learned-model rollout
variant (one per paper network) in 1-2 minutes; Warp caches them (``WARP_CACHE_PATH``, else its
default folder), so later runs on the same machine start at once.

``--aot DIR`` builds that cache for another machine: the CUDA code is compiled with NVRTC for compute
capability ``--arch`` (no GPU needed) into the Warp kernel cache folder DIR (under DIR/<warp-lang
version>/, one folder per module, named by its content hash and block_dim, as a CUDA launch looks it
up). Run the GPU machine with ``WARP_CACHE_PATH=DIR`` (or copy DIR's contents into its cache folder)
and the same warp-lang version, and it loads these cubins instead of compiling them. The fused
rollouts are compiled in the tilings ``auto`` picks on the target GPU (its measured tiling table with
``--gpu-name``, else the rule for ``--sms`` and ``--shared-bytes``:
an H100's or H200's by default) for each of ``--envs`` environments of the task's paper particles, or
in the ``--tiling`` given; the GPU machine must load cubins (``WARPMB_CUDA_OUTPUT=cubin``, the
default; ``--ptx-arch 75`` also writes the PTX that Warp's own choice loads there). mujoco-warp's
modules (unless ``--no-true``) are found by running one rollout of each task on Warp's CPU device and
compiled at their default block_dim, which its launches without an explicit one use on the GPU;
kernels that only a CUDA run takes, or that it launches with another block_dim, still compile there.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Iterator

import torch
import warp as wp

from .backends.learned_warp import WarpEnsembleDynamics
from .backends.mujoco_warp import MujocoWarp
from .backends.protocol import StartStates
from .config import MODEL_TYPES, paper_planner
from .devices import resolve_device
from .ensemble import paper_ensemble
from .kernels import ensemble_mlp
from .kernels.rollout import (PRECISIONS, TileConfig, check_rollout_tiled, compile_rollout_aot,
                              pick_tiling)
from .tasks import TASK_NAMES, get_task
from .tiling_table import check_tilings_fit, fitting_tilings_text, table_tiling

H100_ARCH = 90
H100_SMS = 132
H100_SHARED_BYTES = 232_448
"""An H100's (and H200's) compute capability, SM count and opt-in shared memory per block (227 KiB)."""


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


def cache_folder(folder: Path) -> Path:
    """The folder Warp reads its kernels from with ``WARP_CACHE_PATH=folder``: folder/<warp-lang version>."""
    return Path(os.path.realpath(folder)) / wp.config.version


@contextlib.contextmanager
def kernel_cache_at(folder: Path) -> Iterator[Path]:
    """Warp's kernel cache redirected to cache_folder(folder) while inside (what compile_aot_module
    writes to); the process's own cache is restored on the way out."""
    previous = wp.config.kernel_cache_dir
    target = cache_folder(folder)
    target.mkdir(parents=True, exist_ok=True)
    wp.config.kernel_cache_dir = str(target)
    try:
        yield target
    finally:
        wp.config.kernel_cache_dir = previous


@dataclasses.dataclass(frozen=True)
class AotTarget:
    """The GPU that ``--aot`` compiles for."""

    arch: int = H100_ARCH
    sms: int = H100_SMS
    shared_bytes: int = H100_SHARED_BYTES
    ptx_arch: int | None = None
    gpu_name: str | None = None
    """Its device name (as bench records it): where warpmb has its tiling table (warpmb.tiling_table),
    ``auto`` takes the table's tilings there, so these are compiled; None: the rule's only."""


def aot_rollouts(task_name: str, kind: str, target: AotTarget, tilings: list[TileConfig | None],
                 n_envs: list[int], precisions: list[str | None]):
    """The paper ``kind`` network's parameters for the task and the tilings to compile for ``target``:
    ``auto`` (None) is the tiling ``auto`` picks there (its table's, else auto_tiling's rule) for each of
    ``n_envs`` x the paper's particles,
    each in each of ``precisions`` (None: the tiling's own). ValueError if one cannot launch there."""
    params = ensemble_mlp.params_from_torch(paper_ensemble(task_name, "cpu", kind, seed=None))
    particles = paper_planner(get_task(task_name).domain).n_particles
    def auto(seqs: int, precision: str) -> TileConfig:
        chosen = None
        if target.gpu_name is not None:
            chosen = table_tiling(params, seqs, precision, target.gpu_name, target.shared_bytes, allow_fallback=False)
        return chosen[0] if chosen else pick_tiling(params, seqs, target.sms, target.shared_bytes, precision)

    out = []
    for pr in precisions:
        for tl in tilings:
            picked = [auto(b * particles, pr or "fp32") for b in n_envs] \
                if tl is None else [dataclasses.replace(tl, precision=pr) if pr else tl]
            for cand in picked:
                try:
                    check_rollout_tiled(params, cand, target.shared_bytes)
                except ValueError as e:
                    fits = fitting_tilings_text(params, cand, target.shared_bytes)
                    raise ValueError(f"{task_name} {kind} tiling {cand} cannot launch on the --aot GPU "
                                     f"({target.shared_bytes} shared bytes per block): {e}; these fit: {fits}") from None
                out.append(cand)
    return params, list(dict.fromkeys(out))


def compile_true_aot(task_names: list[str], arch: int, folder: Path) -> int:
    """Compiles, for ``arch`` into the kernel cache folder ``folder`` (see kernel_cache_at), every Warp
    module a mujoco-warp rollout of the tasks loads: found by running one rollout of each on Warp's CPU
    device (its CPU build stays in the process's own cache). Returns the number of modules."""
    from warp._src import context  # the loaded modules: no public listing

    for name in task_names:
        t0 = time.perf_counter()
        warm_up_true(name, torch.device("cpu"))
        print(f"{name:18s} true/mujoco-warp on the CPU  {time.perf_counter() - t0:7.1f} s", file=sys.stderr)
    mods = [m for m in context.user_modules.values() if m.execs]
    with kernel_cache_at(folder):
        for m in mods:
            wp.compile_aot_module(m, arch=arch, use_ptx=False)
    return len(mods)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.warmup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present; not with --aot)")
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), help=f"default: all of {', '.join(TASK_NAMES)}")
    p.add_argument("--models", nargs="*", default=list(MODEL_TYPES),
                   help="learned networks: det, stoch (none: only mujoco-warp)")
    p.add_argument("--no-true", action="store_true", help="skip mujoco-warp")
    p.add_argument("--tiling", nargs="+", default=None, metavar="R,C,BD",
                   help="tile sizes rows,chunk,block_dim of the fused rollout (,register: the register GEMM), or "
                        "auto: the one auto picks for each of --envs (default: auto)")
    p.add_argument("--envs", nargs="+", type=int, default=[5],
                   help="batch sizes whose auto tiling to compile (default: 5, evaluate's batch)")
    p.add_argument("--precision", nargs="+", default=None, choices=PRECISIONS,
                   help="matmul precision(s) of the fused rollout, each compiled (default: the tiling's, "
                        "fp32 for auto)")
    aot = p.add_argument_group("ahead of time, for a GPU elsewhere")
    aot.add_argument("--aot", type=Path, default=None, metavar="DIR",
                     help="compile for --arch without a GPU into the Warp kernel cache folder DIR (run the GPU "
                          "machine with WARP_CACHE_PATH=DIR and the same warp-lang version)")
    aot.add_argument("--arch", type=int, default=None,
                     help=f"with --aot: the GPU's compute capability (default {H100_ARCH}: H100, H200)")
    aot.add_argument("--sms", type=int, default=None,
                     help=f"with --aot: its SM count, for the auto tilings (default {H100_SMS})")
    aot.add_argument("--shared-bytes", type=int, default=None,
                     help=f"with --aot: its opt-in shared memory per block (default {H100_SHARED_BYTES})")
    aot.add_argument("--gpu-name", default=None, metavar="NAME",
                     help="with --aot: its device name, e.g. 'NVIDIA H200', for the tilings auto takes there from "
                          "warpmb's measured tiling table (default: the rule's tilings only)")
    aot.add_argument("--ptx-arch", type=int, default=None,
                     help="with --aot: also PTX of the rollouts for this arch (75: what Warp's own CUDA output "
                          "choice loads on newer drivers)")
    args = p.parse_args(argv)
    target_args = {"--arch": args.arch, "--sms": args.sms, "--shared-bytes": args.shared_bytes,
                   "--ptx-arch": args.ptx_arch, "--gpu-name": args.gpu_name}
    try:
        if args.aot is None:
            given = [k for k, v in target_args.items() if v is not None]
            if given:
                raise ValueError(f"{', '.join(given)} appl{'y' if len(given) > 1 else 'ies'} only with --aot DIR")
            device = resolve_device(args.device)
        elif args.device is not None:
            raise ValueError(f"--device {args.device} does not apply with --aot: it compiles for --arch without a GPU")
        for t in args.tasks:
            get_task(t)
        for k in args.models:
            if k not in MODEL_TYPES:
                raise ValueError(f"--models {k!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
        tilings = [None if x == "auto" else TileConfig.parse(x) for x in args.tiling] if args.tiling else [None]
        if min(args.envs) < 1:
            raise ValueError(f"--envs {args.envs} must be >= 1")
        precisions = list(dict.fromkeys(args.precision)) if args.precision else [None]
        if args.aot is None:
            for tl in (tl for tl in tilings if tl is not None):
                check_tilings_fit(args.tasks, args.models, [tl], precisions if args.precision else [tl.precision],
                                  device)
        else:
            d = AotTarget()
            target = AotTarget(d.arch if args.arch is None else args.arch, d.sms if args.sms is None else args.sms,
                               d.shared_bytes if args.shared_bytes is None else args.shared_bytes, args.ptx_arch,
                               args.gpu_name)
            for name, v in (("--arch", target.arch), ("--sms", target.sms), ("--shared-bytes", target.shared_bytes),
                            ("--ptx-arch", target.ptx_arch)):
                if v is not None and v < 1:
                    raise ValueError(f"{name} {v} must be >= 1")
            if args.aot.exists() and not args.aot.is_dir():
                raise ValueError(f"--aot {args.aot} is not a directory")
            plans = [(t, k, *aot_rollouts(t, k, target, tilings, args.envs, precisions))
                     for t in args.tasks for k in args.models]
    except ValueError as e:
        p.error(str(e))
    if args.aot is not None:
        for t, k, params, variants in plans:
            for tiling in variants:
                t0 = time.perf_counter()
                with kernel_cache_at(args.aot):
                    paths = compile_rollout_aot(params, t, tiling, target.arch)
                    if target.ptx_arch:
                        paths += compile_rollout_aot(params, t, tiling, target.ptx_arch, use_ptx=True)
                print(f"{t:18s} learned/warp {k:5s} {str(tiling):24s} sm_{target.arch} "
                      f"{time.perf_counter() - t0:7.1f} s  {paths[0].parent.name}", file=sys.stderr)
        if not args.no_true:
            t0 = time.perf_counter()
            n = compile_true_aot(args.tasks, target.arch, args.aot)
            print(f"true/mujoco-warp: {n} modules for sm_{target.arch} in {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
        print(f"kernels for sm_{target.arch} in {cache_folder(args.aot)}: run the GPU machine with "
              f"WARP_CACHE_PATH={args.aot} and warp-lang {wp.config.version}", file=sys.stderr)
        return 0
    for t in args.tasks:
        if not args.no_true:
            t0 = time.perf_counter()
            warm_up_true(t, device)
            print(f"{t:18s} true/mujoco-warp      {time.perf_counter() - t0:7.1f} s", file=sys.stderr)
        for k in args.models:
            for tl, b in [(tl, b) for tl in tilings for b in (args.envs if tl is None else [1])]:
                for precision in precisions:
                    t0 = time.perf_counter()
                    tiled = warm_up_learned(t, k, device, tl, b, precision)
                    name = (str(tl) if tl else f"auto B={b}") + (f" {precision}" if precision else "")
                    print(f"{t:18s} learned/warp {k:5s} {name:24s} {'tiled' if tiled else 'fallback':8s} "
                          f"{time.perf_counter() - t0:7.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
