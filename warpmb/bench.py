"""The main job: latency and throughput of one planning step, per task, implementation and batch.

    python -m warpmb.bench                 # GPU when present, else CPU
    python -m warpmb.bench --quick         # two tasks, small batches: seconds on a CPU

For each task's paper configuration (particles, horizon, control points) it times the planning
step (sampling, rollout, elite update) of B environments at once: the median latency over
``--repeats`` steps after warm-up, and throughput as planning steps per second (B / latency).
Implementations: the true model in mujoco-warp, in C MuJoCo's threaded rollout (``--threads``, default
every core) and, opt-in, in MJX (``true/mjx``, MuJoCo's JAX port: one jit-compiled vmap over the worlds of
a scan over the horizon; it needs ``pip install -e ".[peers]"`` and is skipped with a notice without it);
the paper's 5-member network per task (``--models``: deterministic by default, ``stoch`` the Gaussian
one; randomly initialised: timing does not depend on the weights) in Warp (``learned/warp-graph``: the
whole planning step as Warp launches, one CUDA graph; ``learned/warp``: the fused Warp rollout under the
torch CEM), and in torch: eager, with the horizon
under a CUDA graph (``learned/torch-graph``), and with each step fused by torch.compile and the
horizon under a CUDA graph (``learned/torch-compile``, the strongest torch baseline; its first
compile per shape takes tens of seconds, outside the timing). Each record's ``warmup_s`` is what came
before the timing: building the implementation, its compiles and the warm-up planning steps.
``--precision fp32 tf32 fp16 bf16`` times the learned models with TF32 matmuls and with mixed precision
too (16-bit matmul inputs, fp32 accumulation; Warp's tile matmuls and torch's alike; the true model runs
once). Results go to ``OUT/bench.json`` (one record per
measurement, with its precision) and ``OUT/bench.md`` (a table with the device, versions and date);
the device's measured matmul peak at each precision timed is recorded beside them.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import storage
from .agent import MPCAgent
from .backends import PEER_BACKENDS, TRUE_BACKENDS, Dynamics, make_true_dynamics
from .backends.learned import TorchEnsembleDynamics, torch_matmul_precision
from .ensemble import LOW_PRECISION_DTYPES
from .backends.mujoco_c import default_threads
from .config import MODEL_TYPES, default_elites, paper_model, paper_planner
from .ensemble import paper_ensemble
from .devices import device_name, resolve_device
from .evaluate import episode_seed
from .kernels.rollout import PRECISIONS, TileConfig
from .progress import progress_bar
from .tasks import TASK_NAMES, get_task
from .tiling_table import check_tilings_fit

QUICK_TASKS = ("cartpole-swingup", "walker-walk")
LEARNED_IMPLS = ("learned/warp-graph", "learned/warp", "learned/torch-eager", "learned/torch-graph",
                 "learned/torch-compile")
IMPLS = tuple(f"true/{b}" for b in TRUE_BACKENDS + PEER_BACKENDS) + LEARNED_IMPLS
CUDA_ONLY = ("learned/torch-graph", "learned/torch-compile")
OPT_IN = ("learned/torch-compile", "true/mjx")
"""Timed only when named (--impls): their compiles take tens of seconds to minutes per task and batch size."""
ON_DEVICE_TRUE = ("true/mujoco-warp", "true/mjx")
"""True models that run (and are planned) on the bench's device; true/mujoco-c runs on the CPU."""
WARP_IMPLS = ("learned/warp-graph", "learned/warp")


def default_impls(device: torch.device) -> list[str]:
    """On CUDA every implementation but the opt-in ones (``OPT_IN``: torch-compile's inductor compile, MJX's
    XLA compile, tens of seconds or more per task and batch size; --impls names them); on the CPU the ones
    that run well there."""
    if device.type == "cuda":
        return [i for i in IMPLS if i not in OPT_IN]
    return ["true/mujoco-c", "learned/torch-eager"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


PEAK_SAMPLES = 7
PEAK_SAMPLE_S = 0.1
"""The matmul peak is the best of PEAK_SAMPLES timings, each of enough products to last PEAK_SAMPLE_S
seconds: one short timing on a busy CPU read half the peak, and a learned model then showed 217% of it."""


def matmul_peak_flops(device: torch.device, n: int | None = None, repeats: int | None = None,
                      precision: str = "fp32", samples: int = PEAK_SAMPLES) -> float:
    """Measured matmul throughput [FLOP/s] of an n x n product on ``device`` at ``precision``: fp32
    with TF32 off ("fp32") or on ("tf32"), or fp16/bf16 operands with fp32 accumulation: the best of
    ``samples`` timings of ``repeats`` products each (default: as many as last PEAK_SAMPLE_S seconds).
    Default n: 8192 on CUDA; on the CPU 1024, and 256 at 16 bits, whose CPU matmul is about 100x slower
    than fp32's (one 1024 x 1024 product takes seconds and the measurement half a minute)."""
    dtype = LOW_PRECISION_DTYPES.get(precision, torch.float32)
    n = n or (8192 if device.type == "cuda" else 256 if dtype != torch.float32 else 1024)
    with torch_matmul_precision(precision):
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)

        def timed(k: int) -> float:
            _sync(device)
            t0 = time.perf_counter()
            for _ in range(k):
                a @ b
            _sync(device)
            return time.perf_counter() - t0
        timed(2)  # warm-up
        if repeats is None:
            repeats, dt = 1, timed(1)
            while dt < PEAK_SAMPLE_S:
                repeats = max(repeats * 2, int(repeats * PEAK_SAMPLE_S / max(dt, 1e-9)))
                dt = timed(repeats)
        best = min(timed(repeats) for _ in range(samples))
        return 2 * n**3 * repeats / best


def share_of_peak(flop_per_s: float, peak_tflops: float) -> str:
    """"TFLOP/s (% of peak)" of a measurement, both to 3 significant digits; above the measured peak the
    share is not printed but flagged: it can only be an error of one of the two measurements."""
    tf = flop_per_s / 1e12
    if tf > peak_tflops:
        return f"{tf:.3g} (above the measured peak {peak_tflops:.3g}: a measurement error)"
    return f"{tf:.3g} ({100 * tf / peak_tflops:.3g}%)"


def make_impl(impl: str, task_name: str, plan_dt: float, device: torch.device,
              tiling: TileConfig | None = None, precision: str = "fp32",
              threads: int | None = None, model: str = "det") -> tuple[Dynamics, torch.device]:
    """The dynamics of implementation ``impl`` (one of ``IMPLS``) and the device it runs on; ``tiling``
    sets the Warp rollout's tile sizes (None: "auto", chosen per batch shape), ``precision`` its
    matmuls' (torch's follow torch_matmul_precision), ``threads`` true/mujoco-c's (None: every core),
    ``model`` the learned implementations' paper network ("det" or "stoch", MODEL_TYPES)."""
    task = get_task(task_name)
    if impl.startswith("true/"):
        dev = device if impl in ON_DEVICE_TRUE else torch.device("cpu")
        return make_true_dynamics(impl.removeprefix("true/"), task, plan_dt, dev, nthread=threads), dev
    net = paper_ensemble(task_name, device, model)
    if impl in ("learned/warp", "learned/warp-graph"):
        from .backends.learned_warp import WarpEnsembleDynamics
        return WarpEnsembleDynamics(net, task, tiling=tiling or "auto", precision=precision), device
    if impl == "learned/torch-compile":
        torch._dynamo.reset()  # a fresh recompile budget per configuration (tasks x batch sizes exceed it)
    if impl in ("learned/torch-eager", "learned/torch-graph", "learned/torch-compile"):
        return TorchEnsembleDynamics(net, task, cuda_graph=impl != "learned/torch-eager",
                                     compile=impl == "learned/torch-compile", precision=precision), device
    raise ValueError(f"unknown implementation {impl!r}; known: {', '.join(IMPLS)}")


@functools.lru_cache(maxsize=8)
def _reset_envs(task_name: str, n_envs: int) -> tuple:
    """``n_envs`` reset environments of the task (episode seeds 0..n-1), built once per bench run."""
    task = get_task(task_name)
    envs = tuple(task.make_env(episode_seed(0, i)) for i in range(n_envs))
    for e in envs:
        e.reset()
    return envs


def time_planning_step(task_name: str, impl: str, n_envs: int, device: torch.device, repeats: int,
                       warmup: int = 2, particles: int | None = None, tiling: TileConfig | None = None,
                       precision: str = "fp32", threads: int | None = None, model: str = "det") -> dict:
    """Times ``repeats`` planning steps of ``impl`` for ``n_envs`` environments (paper MPC settings);
    ``tiling`` applies to the Warp implementations, ``precision`` (one of PRECISIONS) to the learned
    models' matmuls, ``threads`` to true/mujoco-c (None: every core), ``model`` ("det" or "stoch") names the
    learned implementations' paper network (the record's ``model``). The record's ``warmup_s`` is the
    time from building the implementation to the end of its ``warmup`` untimed planning steps."""
    with torch_matmul_precision(precision):
        return _time_planning_step(task_name, impl, n_envs, device, repeats, warmup, particles, tiling, precision,
                                   threads, model)


def _time_planning_step(task_name, impl, n_envs, device, repeats, warmup, particles, tiling, precision,
                        threads, model) -> dict:
    task = get_task(task_name)
    cfg = paper_planner(task.domain)
    learned = impl.startswith("learned/")
    if learned:  # plan at the learned model's time step, over the same horizon
        cfg = cfg.replace(plan_dt=paper_model(task.domain, model).dt)
    if particles:
        cfg = cfg.replace(n_particles=particles, n_elites=default_elites(particles, cfg.n_elites))
    warp = impl in WARP_IMPLS
    envs = _reset_envs(task_name, n_envs)  # (built once per run: not part of any implementation's warm-up)
    t_build = time.perf_counter()
    dynamics, dyn_device = make_impl(impl, task_name, cfg.plan_dt, device, tiling if warp else None, precision,
                                     threads, model)
    if warp:  # compiles the network's kernels (minutes on a fresh GPU machine), outside the timing
        dynamics.warm_up(n_envs, cfg.n_particles)
    agent = MPCAgent(task, cfg, dynamics, n_envs, dyn_device, warp_planner=impl == "learned/warp-graph")
    start = agent.start_states(envs)
    for _ in range(warmup):  # the first compiles what was not compiled yet (CUDA graphs, MJX's XLA)
        agent.planner.plan(dynamics, start)
    _sync(dyn_device)
    warmup_s = time.perf_counter() - t_build
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.planner.plan(dynamics, start)
        _sync(dyn_device)
        times.append(time.perf_counter() - t0)
    lat = statistics.median(times)
    rows = n_envs * cfg.n_particles * cfg.n_steps  # (environment, particle, step) triples per plan
    if learned:
        m = paper_model(task.domain, model)
        flops = rows * m.ensemble_size * m.flops_per_row_step(task.obs_dim, task.act_dim)
        ran = precision if not warp or dynamics.tiled else "fp32"  # the per-step fallback computes in fp32
        extra = dict(flop_per_s=flops / lat, physics_steps_per_s=None, precision=ran)
    else:
        extra = dict(flop_per_s=None, physics_steps_per_s=rows * task.substeps(cfg.plan_dt) / lat,
                     precision=getattr(dynamics, "precision", "fp32" if impl == "true/mujoco-warp" else "fp64"))
    chosen, _, source = dynamics.tiling_choice(n_envs, cfg.n_particles) if warp else (None, None, None)
    return dict(task=task_name, impl=impl, model=model if learned else None, device=str(dyn_device),
                device_name=device_name(dyn_device),
                n_envs=n_envs, n_particles=cfg.n_particles, n_elites=cfg.n_elites,
                tiling=(str(chosen) if tiling else f"auto:{chosen}") if warp else None,
                tiling_source=source,
                tiled=dynamics.tiled if warp else None,  # False: the network did not fit, the fallback ran
                threads=dynamics.nthread if impl == "true/mujoco-c" else None,
                horizon_steps=cfg.n_steps, repeats=repeats, warmup_steps=warmup, warmup_s=warmup_s,
                latency_ms=1e3 * lat, latency_p90_ms=1e3 * float(np.percentile(times, 90)),
                steps_per_s=n_envs / lat, **extra)


UNTRACEABLE = {("learned/torch-compile", "stoch"): "torch.compile cannot trace the Gaussian head's seeded "
                                                    "torch.randn(generator=...)"}
"""(implementation, model) pairs bench skips, with the reason it prints."""


def bench_jobs(tasks: list[str], precisions: list[str], models: list[str], impls: list[str], envs: list[int],
               tilings: list) -> list[tuple]:
    """The (task, impl, B, tiling, precision, model) configurations to time, in order: the learned
    implementations at every precision and model, each Warp one in every tiling, the true model once per
    task and B; without the UNTRACEABLE pairs (one notice on stderr each)."""
    for (impl, model), why in UNTRACEABLE.items():
        if impl in impls and model in models:
            print(f"warpmb bench: skipping {impl} for the {model} networks: {why}", file=sys.stderr)
    return [(t, i, b, tl, pr, m) for t in tasks for pr in precisions for m in models for i in impls for b in envs
            for tl in (tilings if i in WARP_IMPLS else [None])
            if (i.startswith("learned/") and (i, m) not in UNTRACEABLE) or
            (i.startswith("true/") and pr == precisions[0] and m == models[0])]


def skip_unavailable_peers(impls: list[str], device: torch.device) -> list[str]:
    """``impls`` without true/mjx where jax or mujoco-mjx cannot be imported, or jax cannot use ``device``
    (one notice on stderr)."""
    if "true/mjx" not in impls:
        return impls
    from .backends import mjx
    why = mjx.unavailable(device)
    if why is None:
        return impls
    print(f"warpmb bench: skipping true/mjx: {why}", file=sys.stderr)
    return [i for i in impls if i != "true/mjx"]


def _versions(impls: list[str]) -> dict[str, str]:
    """storage.versions(), with jax's and mujoco-mjx's where true/mjx is timed."""
    out = storage.versions()
    if "true/mjx" in impls:
        from importlib import metadata
        for pkg in ("jax", "jaxlib", "mujoco-mjx"):
            with contextlib.suppress(metadata.PackageNotFoundError):
                out[pkg] = metadata.version(pkg)
    return out


def _warp_cuda_build() -> dict:
    """What the Warp kernels are compiled to (kernels.CUDA_OUTPUT), the CUDA driver and Warp's CUDA
    toolkit ("13.4"; the driver None without one): Warp's own output choice (WARPMB_CUDA_OUTPUT=auto)
    is PTX for sm_75 only when the driver is not older than the toolkit; and the fused rollout's weight
    staging rows (rollout.STAGE_ROWS, WARPMB_STAGE_ROWS), its GEMM (rollout.GEMM, WARPMB_GEMM) and the
    blocks per SM its register cap leaves room for (rollout.MIN_BLOCKS, WARPMB_MIN_BLOCKS)."""
    import warp as wp

    from . import kernels
    from .kernels import rollout
    kernels.init_warp()  # (before Warp's own lazy init would print its missing-driver warning on a CPU machine)
    fmt = lambda v: None if v is None else ".".join(map(str, v))  # noqa: E731
    return dict(warp_cuda_output=kernels.CUDA_OUTPUT, cuda_driver=fmt(wp.get_cuda_driver_version()),
                warp_cuda_toolkit=fmt(wp.get_cuda_toolkit_version()), stage_rows=rollout.STAGE_ROWS,
                gemm=_gemm_text(rollout), min_blocks=rollout.MIN_BLOCKS)


def _gemm_text(rollout) -> str:
    """WARPMB_GEMM and what it gives each precision, e.g. "auto (fp32 scalar, tf32 mathdx)"."""
    def one(precision: str) -> str:
        try:
            return rollout.gemm_for(precision)
        except ValueError:
            return "refused"
    return f"{rollout.GEMM} ({', '.join(f'{p} {one(p)}' for p in rollout.PRECISIONS)})"


def peak_key(precision: str) -> str:
    """The bench header's key of the measured matmul peak at ``precision`` [TFLOP/s]."""
    return "matmul_peak_tflops" if precision == "fp32" else f"matmul_peak_{precision}_tflops"


PEAK_WORDS = {"tf32": "TF32 (torch with TF32 on)", "fp16": "fp16 (fp16 operands, fp32 accumulation)",
              "bf16": "bf16 (bf16 operands, fp32 accumulation)"}


def to_markdown(records: list[dict], header: dict) -> str:
    peaks = {p: header.get(peak_key(p)) for p in PRECISIONS}
    lines = [f"# warpmb bench: {header['device_name']} ({header['date']})", "",
             f"fp32 matmul peak (measured, TF32 off, best of {header.get('peak_samples', 1)} timings): "
             f"{peaks['fp32']:.3g} TFLOP/s  "]
    others = [p for p in PRECISIONS if p != "fp32" and peaks[p]]
    for p in others:
        lines.append(f"{PEAK_WORDS[p]} matmul peak (measured): {peaks[p]:.3g} TFLOP/s  ")
    if others:
        lines.append("a learned model's % is of the peak at its precision  ")
    lines += ["versions: " + ", ".join(f"{k} {v}" for k, v in header["versions"].items())
              + f"; Warp CUDA output: {header.get('warp_cuda_output', 'auto')} (WARPMB_CUDA_OUTPUT), CUDA driver "
              f"{header.get('cuda_driver')}, Warp's toolkit {header.get('warp_cuda_toolkit')}; weight staging rows "
              f"{header.get('stage_rows', 0)} (WARPMB_STAGE_ROWS), GEMM {header.get('gemm', 'mathdx')} (WARPMB_GEMM), "
              f"register cap for {header.get('min_blocks', 1)} block(s) per SM (WARPMB_MIN_BLOCKS); true/mujoco-c "
              f"threads: {header.get('threads', '-')}; warm-up: building, compiling and the untimed planning steps "
              "before the timing", "",
              "| task | impl | model | precision | tiling | device | B | particles | warm-up [s] | latency [ms] | "
              "planning steps/s | physics steps/s | TFLOP/s (% of peak) |",
              "|---|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in records:
        phys = f"{r['physics_steps_per_s']:.3g}" if r["physics_steps_per_s"] else "-"
        peak = peaks.get(r.get("precision")) or peaks["fp32"]
        fl = share_of_peak(r["flop_per_s"], peak) if r["flop_per_s"] else "-"
        tiling = (r.get("tiling") or "-") + (" (fallback)" if r.get("tiled") is False else "")
        warm = f"{r['warmup_s']:.3g}" if r.get("warmup_s") is not None else "-"
        lines.append(f"| {r['task']} | {r['impl']} | {r.get('model') or '-'} | {r.get('precision', '-')} | {tiling} | {r['device_name']} | "
                     f"{r['n_envs']} | {r['n_particles']} | {warm} | "
                     f"{r['latency_ms']:.2f} | {r['steps_per_s']:.1f} | {phys} | {fl} |")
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
                   help=f"implementations to time, of {', '.join(IMPLS)} (default: all but {' and '.join(OPT_IN)} "
                        "on CUDA; true/mujoco-c and learned/torch-eager on the CPU); true/mjx needs "
                        "pip install -e '.[peers]' and is skipped with a notice without it")
    p.add_argument("--repeats", type=int, default=None, help="timed planning steps (default: 20 on CUDA, 5 on the CPU)")
    p.add_argument("--particles", type=int, default=None, help="override the paper's particle count")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="threads of true/mujoco-c's rollout (default: every core this process may use)")
    p.add_argument("--tiling", nargs="+", default=None, metavar="R,C,BD",
                   help="tile sizes rows,chunk,block_dim of the Warp rollout to time, e.g. 16,16,128 32,32,256, "
                        "with ,register for the register GEMM (64,32,256,register), or auto (default: auto, the "
                        "GPU's measured tiling table, else kernels.rollout.auto_tiling, per batch shape)")
    p.add_argument("--precision", nargs="+", default=["fp32"], choices=PRECISIONS,
                   help="matmul precisions of the learned models to time (default fp32): tf32 gives the Warp "
                        "rollout TF32 tile matmuls and torch TF32 matmuls; fp16 and bf16 mixed precision in "
                        "both (16-bit weights, inputs and activations, fp32 accumulation, state and rewards); "
                        "the true model runs once")
    p.add_argument("--models", nargs="+", default=["det"], choices=MODEL_TYPES,
                   help="the learned implementations' paper networks: det (deterministic, the default), stoch "
                        "(Gaussian head), or both")
    p.add_argument("--out", type=Path, default=Path("runs/bench"),
                   help="folder for bench.json and bench.md (default runs/bench)")
    args = p.parse_args(argv)
    try:
        storage.check_out_folder(args.out)
        device = resolve_device(args.device)
        tasks = args.tasks or (list(QUICK_TASKS) if args.quick else list(TASK_NAMES))
        for t in tasks:
            get_task(t)
        gpu = device.type == "cuda"
        envs = args.envs or ([1, 16, 64] if gpu and not args.quick else [1, 4])
        repeats = args.repeats or (20 if gpu and not args.quick else 5)
        particles = args.particles or (50 if args.quick else None)
        impls = args.impls or default_impls(device)
        tilings = [None if x == "auto" else TileConfig.parse(x) for x in args.tiling] if args.tiling else [None]
        for tl in tilings:
            if tl is not None and tl.precision != "fp32":
                raise ValueError(f"--tiling {tl}: give the precision with --precision {tl.precision} (it applies "
                                 "to torch too), not in the tiling")
        if any(i in WARP_IMPLS for i in (args.impls or default_impls(device))):
            check_tilings_fit(tasks, list(dict.fromkeys(args.models)), [tl for tl in tilings if tl is not None],
                              list(dict.fromkeys(args.precision)), device)
        threads = args.threads or default_threads()
        for name, vals in (("--envs", envs), ("--repeats", [repeats]), ("--particles", [particles or 1]),
                           ("--threads", [1 if args.threads is None else args.threads])):
            if min(vals) < 1:
                raise ValueError(f"{name} {vals} must be >= 1")
        for i in impls:
            if i not in IMPLS:
                raise ValueError(f"--impls {i!r} is not known; allowed: {', '.join(IMPLS)}")
            if i in CUDA_ONLY and device.type != "cuda":
                raise ValueError(f"--impls {i} needs CUDA; this run is on {device}")
    except ValueError as e:
        p.error(str(e))
    impls = skip_unavailable_peers(impls, device)
    precisions = list(dict.fromkeys(args.precision))
    if particles:
        counts = {default_elites(particles, paper_planner(get_task(t).domain).n_elites) for t in tasks}
        print(f"warpmb bench: --particles {particles}: {', '.join(map(str, sorted(counts)))} elites (the paper's, one "
              "per 10 particles at most, at least 2, at most the particles)", file=sys.stderr)
    build = _warp_cuda_build()
    header = dict(device=str(device), device_name=device_name(device), date=time.strftime("%Y-%m-%d"),
                  versions=_versions(impls), matmul_peak_tflops=matmul_peak_flops(device) / 1e12,
                  peak_samples=PEAK_SAMPLES, threads=threads, **build)
    for pr in precisions:
        if pr != "fp32":
            header[peak_key(pr)] = matmul_peak_flops(device, precision=pr) / 1e12
    print(f"warpmb bench on {header['device_name']}: matmul peak " + ", ".join(
        f"{pr} {header[peak_key(pr)]:.3g}" for pr in PRECISIONS if peak_key(pr) in header) + " TFLOP/s",
        file=sys.stderr)
    records = []
    jobs = bench_jobs(tasks, precisions, list(dict.fromkeys(args.models)), impls, envs, tilings)
    for t, impl, b, tl, pr, m in progress_bar(jobs, desc="bench", unit="config"):
        r = time_planning_step(t, impl, b, device, repeats, particles=particles, tiling=tl, precision=pr,
                               threads=threads, model=m)
        records.append(r)
        src = f" [{r['tiling_source']}]" if r.get("tiling_source") not in (None, "given") else ""
        tqdm.write(f"{t:18s} {r['impl']:20s} {r['model'] or '':5s} {r['tiling'] or '':24s} B={b:3d}  {r['latency_ms']:9.2f} ms  "
                   f"{r['steps_per_s']:8.1f} plans/s  (warm-up {r['warmup_s']:.1f} s){src}", file=sys.stderr)
        storage.write_json(args.out / "bench.json", dict(header, records=records))  # partial results survive
    md = to_markdown(records, header)
    storage.write_text(args.out / "bench.md", md)
    print(md, flush=True)
    print(f"warpmb bench: wrote {args.out / 'bench.json'} and {args.out / 'bench.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
