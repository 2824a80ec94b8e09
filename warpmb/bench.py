"""The main job: latency and throughput of one planning step, per task, implementation and batch.

    python -m warpmb.bench                 # GPU when present, else CPU
    python -m warpmb.bench --quick         # a few minutes on a 2-core CPU

For each task's paper configuration (particles, horizon, control points) it times the planning
step (sampling, rollout, elite update) of B environments at once: the median latency over
``--repeats`` steps after warm-up, and throughput as planning steps per second (B / latency).
Implementations: the true model in mujoco-warp and in C MuJoCo's threaded rollout. Results go to
``OUT/bench.json`` (one record per measurement) and ``OUT/bench.md`` (a table with the device,
versions and date); the device's measured fp32 matmul peak is recorded beside them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import storage
from .agent import MPCAgent
from .backends import TRUE_BACKENDS, make_true_dynamics
from .config import paper_planner
from .devices import device_name, resolve_device
from .evaluate import episode_seed
from .tasks import TASK_NAMES, get_task

QUICK_TASKS = ("cartpole-swingup", "walker-walk")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak_flops(device: torch.device, n: int | None = None, repeats: int = 10) -> float:
    """Measured fp32 matmul throughput [FLOP/s] (TF32 off) of an n x n product on ``device``."""
    n = n or (8192 if device.type == "cuda" else 1024)
    prev = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        a = torch.randn(n, n, device=device)
        b = torch.randn(n, n, device=device)
        for _ in range(2):
            a @ b
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(repeats):
            a @ b
        _sync(device)
        return 2 * n**3 * repeats / (time.perf_counter() - t0)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = prev


def time_planning_step(task_name: str, backend: str, n_envs: int, device: torch.device, repeats: int,
                       warmup: int = 2, particles: int | None = None) -> dict:
    """Times ``repeats`` planning steps of the true-model agent for ``n_envs`` environments."""
    task = get_task(task_name)
    cfg = paper_planner(task.domain)
    if particles:
        cfg = cfg.replace(n_particles=particles, n_elites=max(2, min(cfg.n_elites, particles // 10)))
    dyn_device = device if backend == "mujoco-warp" else torch.device("cpu")
    dynamics = make_true_dynamics(backend, task, cfg.plan_dt, dyn_device)
    agent = MPCAgent(task, cfg, dynamics, n_envs, dyn_device)
    envs = [task.make_env(episode_seed(0, i)) for i in range(n_envs)]
    for e in envs:
        e.reset()
    start = agent.start_states(envs)
    for _ in range(warmup):
        agent.planner.plan(dynamics, start)
    _sync(dyn_device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.planner.plan(dynamics, start)
        _sync(dyn_device)
        times.append(time.perf_counter() - t0)
    lat = statistics.median(times)
    physics_steps = n_envs * cfg.n_particles * cfg.n_steps * task.substeps(cfg.plan_dt)
    return dict(task=task_name, impl=f"true/{backend}", device=str(dyn_device), device_name=device_name(dyn_device),
                n_envs=n_envs, n_particles=cfg.n_particles, horizon_steps=cfg.n_steps, repeats=repeats,
                latency_ms=1e3 * lat, latency_p90_ms=1e3 * float(np.percentile(times, 90)),
                steps_per_s=n_envs / lat, physics_steps_per_s=physics_steps / lat, flop_per_s=None)


def to_markdown(records: list[dict], header: dict) -> str:
    lines = [f"# warpmb bench: {header['device_name']} ({header['date']})", "",
             f"fp32 matmul peak (measured, TF32 off): {header['matmul_peak_tflops']:.1f} TFLOP/s  ",
             "versions: " + ", ".join(f"{k} {v}" for k, v in header["versions"].items()), "",
             "| task | impl | device | B | particles | latency [ms] | planning steps/s | physics steps/s |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in records:
        lines.append(f"| {r['task']} | {r['impl']} | {r['device_name']} | {r['n_envs']} | {r['n_particles']} | "
                     f"{r['latency_ms']:.2f} | {r['steps_per_s']:.1f} | {r['physics_steps_per_s']:.3g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--quick", action="store_true", help=f"tasks {', '.join(QUICK_TASKS)}, B = 1 and 4, "
                   "50 particles, 5 repeats")
    p.add_argument("--tasks", nargs="+", default=None, help=f"default: all of {', '.join(TASK_NAMES)}")
    p.add_argument("--envs", nargs="+", type=int, default=None,
                   help="batch sizes B (default: 1 16 64 on CUDA, 1 4 on the CPU)")
    p.add_argument("--impls", nargs="+", default=None,
                   help=f"true-model backends to time, of {', '.join(TRUE_BACKENDS)} (default: those that "
                        "suit the device)")
    p.add_argument("--repeats", type=int, default=None, help="timed planning steps (default: 20 on CUDA, 5 on the CPU)")
    p.add_argument("--particles", type=int, default=None, help="override the paper's particle count")
    p.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
        tasks = args.tasks or (list(QUICK_TASKS) if args.quick else list(TASK_NAMES))
        for t in tasks:
            get_task(t)
        gpu = device.type == "cuda"
        envs = args.envs or ([1, 16, 64] if gpu and not args.quick else [1, 4])
        repeats = args.repeats or (20 if gpu and not args.quick else 5)
        particles = args.particles or (50 if args.quick else None)
        impls = args.impls or (["mujoco-warp", "mujoco-c"] if device.type == "cuda" else ["mujoco-c"])
        for name, vals in (("--envs", envs), ("--repeats", [repeats]), ("--particles", [particles or 1])):
            if min(vals) < 1:
                raise ValueError(f"{name} {vals} must be >= 1")
        for i in impls:
            if i not in TRUE_BACKENDS:
                raise ValueError(f"--impls {i!r} is not known; allowed: {', '.join(TRUE_BACKENDS)}")
    except ValueError as e:
        p.error(str(e))
    header = dict(device=str(device), device_name=device_name(device), date=time.strftime("%Y-%m-%d"),
                  versions=storage.versions(), matmul_peak_tflops=matmul_peak_flops(device) / 1e12)
    print(f"warpmb bench on {header['device_name']}: fp32 matmul peak {header['matmul_peak_tflops']:.1f} TFLOP/s",
          file=sys.stderr)
    records = []
    jobs = [(t, i, b) for t in tasks for i in impls for b in envs]
    for t, impl, b in tqdm(jobs, desc="bench", unit="config", file=sys.stderr):
        r = time_planning_step(t, impl, b, device, repeats, particles=particles)
        records.append(r)
        tqdm.write(f"{t:18s} {r['impl']:18s} B={b:3d}  {r['latency_ms']:9.2f} ms  {r['steps_per_s']:8.1f} plans/s",
                   file=sys.stderr)
        storage.write_json(args.out / "bench.json", dict(header, records=records))  # partial results survive
    md = to_markdown(records, header)
    storage.write_text(args.out / "bench.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
