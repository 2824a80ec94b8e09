"""Runs one of the paper's experiments: every (setting, task, seed) a job, results in a resumable store.

    python -m warpmb.ablate det-vs-stoch --tasks cartpole-swingup --seeds 1 --scale smoke --out runs/abl
    python -m warpmb.ablate det-vs-stoch --scale small --device cuda --workers 4 --data-root data --out runs/abl
    python -m warpmb.ablate ensemble-size --scale paper --backend ray --address auto --device cuda --out /shared/abl

A job collects its dataset (cached in the store, shared between jobs and experiments, or taken from
``--data-root``), trains the model with planner-in-the-loop snapshots and evaluates each snapshot
in the real simulator; each evaluated snapshot is one record in ``DIR/records`` (warpmb.results).
Running the same command again skips finished jobs; a killed run loses at most the jobs in flight
(and those resume from their last training checkpoint and evaluated episodes). Ctrl-C or SIGTERM
(``kill``, a batch scheduler's time limit) stops the workers at once and says what is stored.
Figures and tables: ``python -m warpmb.report DIR``.

Backends: ``local`` runs the jobs one after another, or in a pool of ``--workers`` processes that
share the device; ``ray`` submits every job as a Ray task (``--gpu-share`` of a GPU each) to the
cluster at ``--address`` (a local Ray instance without it); the tasks write into ``--out``, which
must then be on a filesystem every node sees, and warpmb must be installed on every node. A pool
or Ray run trains every model first (a pool ``--train-workers`` at once, Ray as the cluster allows)
and evaluates afterwards: a
training's many small launches crawl beside the evaluations' saturating rollout kernels (H200,
2026-12-13: 285 updates/s beside other trainings, 9 beside finger and walker evaluations).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

from .experiments import EXPERIMENTS, PRECISIONS, SCALES, get_experiment, get_scale
from .progress import progress_bar
from .tasks import TASK_NAMES

BACKENDS = ("local", "ray")


def _epilog() -> str:
    w = max(map(len, EXPERIMENTS))
    lines = ["experiments:"] + [f"  {e.name:<{w}}  {e.doc}" for e in EXPERIMENTS.values()]
    lines += ["", "scales:"] + [f"  {s.name:<{w}}  {s.doc}" for s in SCALES.values()]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m warpmb.ablate", description=__doc__.split("\n\n")[0],
                                epilog=_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", help="one of the experiments listed below")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks (default: the experiment's)")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 per setting and task (default 5)")
    p.add_argument("--scale", default="smoke", help=f"one of {', '.join(SCALES)} (default smoke)")
    p.add_argument("--snapshot-every", type=int, default=None, metavar="N",
                   help="updates between evaluated snapshots (default: the scale's; the scale's updates for the "
                        "final model only); a multiple of the scale's log_every that divides its updates")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N for every job (default: the GPU if present)")
    p.add_argument("--backend", default="local", help=f"one of {', '.join(BACKENDS)} (default local)")
    p.add_argument("--address", default=None, help="ray: the cluster's address (default: a local Ray instance)")
    p.add_argument("--workers", type=int, default=None, help="local: jobs at once in a process pool (default 1)")
    p.add_argument("--train-workers", type=int, default=None,
                   help="local: trainings at once in the pool's first phase (default: --workers)")
    p.add_argument("--train-cuda-graph", action="store_true",
                   help="replay each training update from a CUDA graph (python -m warpmb.train --cuda-graph)")
    p.add_argument("--gpu-share", type=float, default=None,
                   help="ray: the fraction of a GPU each job asks for (default 1 with --device cuda, else 0)")
    p.add_argument("--out", type=Path, default=Path("runs/ablations"), help="the results store (default runs/ablations)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="datasets collected elsewhere: ROOT/<task> (python -m warpmb.collect --out ROOT/<task>)")
    p.add_argument("--learned-backend", default=None, help="learned-model planning backend (default: evaluate's)")
    p.add_argument("--true-backend", default=None, help="true-model planning backend (default: evaluate's)")
    p.add_argument("--learner-precision", default="fp32",
                   help="matmul precision the learner source's rounds plan with: fp32, tf32, fp16 or bf16 (default "
                        "fp32; how the data are collected, not part of the job hash; evaluations stay the setting's)")
    p.add_argument("--settings", nargs="+", default=None, metavar="LABEL",
                   help="run only these settings of the experiment's grid (their labels, as --dry-run lists them)")
    p.add_argument("--dry-run", action="store_true", help="print the jobs and their estimated compute, run nothing")
    p.add_argument("--train-only", action="store_true",
                   help="collect and train every model into the store, evaluate nothing: the same command without "
                        "it evaluates them later, elsewhere too (copy the store's models/ along)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _check(p: argparse.ArgumentParser, args: argparse.Namespace):
    """Validates the options against each other (p.error, exit code 2, before any job starts)."""
    from .backends import LEARNED_IMPLS, TRUE_BACKENDS
    try:
        exp = get_experiment(args.experiment)
        scale = get_scale(args.scale)
    except ValueError as e:
        p.error(str(e))
    if args.snapshot_every is not None:
        try:
            scale = scale.with_snapshots(args.snapshot_every)
        except ValueError as e:
            p.error(str(e))
    tasks = tuple(args.tasks) if args.tasks else exp.default_tasks
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown:
        p.error(f"unknown task {unknown[0]!r}; known tasks: {', '.join(TASK_NAMES)}")
    other = [t for t in tasks if t not in exp.allowed_tasks]
    if other:
        p.error(f"--tasks {other[0]} does not apply to {exp.name}; allowed: {', '.join(exp.allowed_tasks)}")
    if len(set(tasks)) != len(tasks):
        p.error(f"--tasks lists a task twice: {' '.join(tasks)}")
    if args.seeds < 1:
        p.error(f"--seeds {args.seeds} is not allowed; it must be an integer >= 1")
    if args.backend not in BACKENDS:
        p.error(f"--backend {args.backend!r} is not known; allowed: {', '.join(BACKENDS)}")
    if args.backend == "local":
        if args.address is not None:
            p.error(f"--address {args.address} goes with --backend ray, not --backend local")
        if args.gpu_share is not None:
            p.error("--gpu-share goes with --backend ray; the local backend shares the device between --workers")
        for name in ("workers", "train_workers"):
            v = getattr(args, name)
            if v is not None and v < 1:
                p.error(f"--{name.replace('_', '-')} {v} is not allowed; it must be an integer >= 1")
        if args.train_workers is not None and (args.workers or 1) == 1:
            p.error("--train-workers goes with a pool (--workers N, N > 1); one worker runs each job whole")
    else:
        if args.train_workers is not None:
            p.error("--train-workers goes with --backend local; with --backend ray the cluster's resources decide")
        if args.workers is not None:
            p.error("--workers goes with --backend local; with --backend ray the cluster's resources decide")
        if args.gpu_share is not None and not 0 <= args.gpu_share <= 1:
            p.error(f"--gpu-share {args.gpu_share} is not allowed; it must be in [0, 1]")
    if args.learned_backend is not None and args.learned_backend not in LEARNED_IMPLS:
        p.error(f"--learned-backend {args.learned_backend!r} is not known; allowed: {', '.join(LEARNED_IMPLS)}")
    if args.true_backend is not None and args.true_backend not in TRUE_BACKENDS:
        p.error(f"--true-backend {args.true_backend!r} is not known; allowed: {', '.join(TRUE_BACKENDS)}")
    if args.learner_precision not in PRECISIONS:
        p.error(f"--learner-precision {args.learner_precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
    if args.train_only and args.dry_run:
        p.error("--train-only and --dry-run exclude each other: --dry-run runs nothing")
    from .storage import check_out_folder
    try:
        check_out_folder(args.out)
    except ValueError as e:
        p.error(str(e))
    if args.data_root is not None and not args.data_root.is_dir():
        p.error(f"--data-root {args.data_root} is not a directory")
    device = args.device
    if args.backend == "local":
        from .devices import resolve_device
        try:
            device = str(resolve_device(args.device))
        except ValueError as e:
            p.error(str(e))
    else:
        if device is not None and not re.fullmatch(r"cpu|cuda(:\d+)?", device):
            p.error(f"--device {device!r} is not valid; allowed: cpu, cuda, cuda:N")
        if device is None:
            device = "cuda" if (args.gpu_share or 0) > 0 else "cpu"
        if args.gpu_share is None:
            args.gpu_share = 1.0 if device.startswith("cuda") else 0.0
        elif device.startswith("cuda") and args.gpu_share == 0:
            p.error("--gpu-share 0 with --device cuda: a job on the GPU must ask Ray for a share of one")
    if args.train_cuda_graph and not (device or "").startswith("cuda"):
        p.error(f"--train-cuda-graph needs --device cuda, not {device}")
    if args.learned_backend == "torch-graph" and not device.startswith("cuda"):
        p.error("--learned-backend torch-graph needs --device cuda")
    return exp, scale, tasks, device


def _print_plan(exp, scale, jobs, todo, device, out) -> None:
    """The plan's jobs and their compute; ``todo``: those of ``jobs`` not done (main's list, which the dry-run
    listing and the run share; ``estimate`` counts the done jobs from the store itself)."""
    from .jobs import estimate
    est = estimate(jobs)
    print(f"warpmb.ablate: {exp.name} at {scale.name} scale: {est['jobs']} jobs ({est['done']} done, "
          f"{est['jobs'] - est['done']} to run) on {device}; store {out}", file=sys.stderr)
    print(f"  estimated compute (all jobs): {_compute_summary(est)}", file=sys.stderr)
    if 0 < len(todo) < len(jobs):
        left = estimate(todo)
        print(f"  left to run ({left['jobs']} jobs): {_compute_summary(left)}", file=sys.stderr)


def _compute_summary(est: dict[str, int]) -> str:
    """One line of ``jobs.estimate``'s counts: datasets, models and updates, evaluation episodes (per job: a
    job left half done counts all of its checkpoints)."""
    trained, n_data = est["models_trained"], est["datasets"]
    reused = "; those already in the store are reused" if n_data else ""
    return (f"{n_data} datasets to collect ({est['collect_env_steps']:,} env steps{reused}), "
            f"{est['models']} models{f' and {lm} learner-round models' if (lm := est.get('learner_models')) else ''} "
            f"({est['updates']:,} updates"
            f"{f'; {trained} already trained' if trained else ''}), "
            f"{est['eval_episodes']:,} evaluation episodes ({est['eval_env_steps']:,} env steps, "
            f"{est['planning_steps']:,} planning steps)")


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (``kill``, a batch scheduler's time limit or preemption): the run stops as at a Ctrl-C."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """The command; SIGTERM stops it as Ctrl-C does (a run in the background ignores Ctrl-C), exit code 143."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM)
    if in_main_thread:
        signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _main(argv)
    except Terminated:  # before the jobs started or after they ended: nothing in flight
        print("\nwarpmb.ablate: stopped by SIGTERM", file=sys.stderr)
        return 143
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _main(argv: list[str] | None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    exp, scale, tasks, device = _check(p, args)
    from .jobs import plan_jobs
    try:
        jobs = plan_jobs(exp, tasks, args.seeds, scale, args.out, device, args.data_root,
                         args.learned_backend, args.true_backend, args.train_cuda_graph, args.learner_precision,
                         args.settings)
    except ValueError as e:
        p.error(str(e))
    todo = [j for j in jobs if not j.done()]
    _print_plan(exp, scale, jobs, todo, device, args.out)
    if args.dry_run:
        todo_ids = {j.job_id for j in todo}
        for j in jobs:
            print(f"  {'todo' if j.job_id in todo_ids else 'done'}  {j.job_id}  (setting {j.setting.label!r})",
                  file=sys.stderr)
        return 0
    t0 = time.perf_counter()
    if args.train_only:
        trainings = _distinct_models(todo)
        try:
            n_failed = _train_first(trainings, args) if trainings else 0
        except KeyboardInterrupt as stop:
            return _interrupted(jobs, t0, stop)
        print(f"warpmb.ablate: {len(trainings) - n_failed} of {len(trainings)} models trained "
              f"({time.perf_counter() - t0:.1f} s) in {args.out / 'models'}; the same command without --train-only "
              "evaluates them", file=sys.stderr)
        return 1 if n_failed else 0
    bar = progress_bar(total=len(jobs), initial=len(jobs) - len(todo), unit="job", desc=exp.name,
                       enabled=not args.no_progress, dynamic_ncols=True)
    failed: list[tuple[str, str]] = []

    def finished(job, result=None, error=None) -> None:
        bar.update(1)
        if error is not None:
            failed.append((job.job_id, f"{type(error).__name__}: {error}"))
            tqdm.write(f"warpmb.ablate: {job.job_id} FAILED ({type(error).__name__}: {error}); log: "
                       f"{_log(job)}", file=sys.stderr)
        else:
            tqdm.write(f"warpmb.ablate: {job.job_id} {result['status']} ({result['records']} records, "
                       f"{result['wall_s']:.1f} s)", file=sys.stderr)

    def running(n: int) -> None:
        bar.set_postfix(running=n, left=len(jobs) - bar.n - n)

    trainings = _distinct_models(todo)
    try:
        if trainings and (args.backend == "ray" or (args.workers or 1) > 1):
            _train_first(trainings, args)
        if args.backend == "ray":
            _run_ray(todo, args.address, args.gpu_share, finished, running)
        elif (args.workers or 1) == 1:
            _run_serial(todo, finished, running)
        else:
            _run_pool(todo, args.workers, finished, running)
    except KeyboardInterrupt as stop:
        bar.close()
        return _interrupted(jobs, t0, stop)
    running(0)
    bar.close()
    n_done = sum(j.done() for j in jobs)
    print(f"warpmb.ablate: {n_done} of {len(jobs)} jobs done ({time.perf_counter() - t0:.1f} s); records in "
          f"{args.out / 'records' / exp.name}; figures: python -m warpmb.report {args.out}", file=sys.stderr)
    if failed:
        print(f"warpmb.ablate: {len(failed)} job(s) failed (run the same command again to retry them):",
              file=sys.stderr)
        for jid, msg in failed:
            print(f"  {jid}: {msg}", file=sys.stderr)
        return 1
    return 0


def _interrupted(jobs, t0: float, stop: KeyboardInterrupt) -> int:
    """Ctrl-C or SIGTERM (``stop``): say what is stored and how to go on; exit code 130 or 143 (the shell's
    for SIGINT and SIGTERM)."""
    n_done = sum(j.done() for j in jobs)
    how = "stopped by SIGTERM" if isinstance(stop, Terminated) else "interrupted"
    print(f"\nwarpmb.ablate: {how} after {time.perf_counter() - t0:.1f} s; {n_done} of {len(jobs)} jobs "
          "done and stored, the others resume from their last checkpoint: run the same command again",
          file=sys.stderr)
    return 143 if isinstance(stop, Terminated) else 130


def _distinct_models(jobs) -> list:
    """One job per model still to train (jobs sharing a model train it once)."""
    seen, out = set(), []
    for j in jobs:
        if j.learned and j.model_path() not in seen:
            seen.add(j.model_path())
            out.append(j)
    return out


def _train_first(trainings, args) -> int:
    """The first phase of a pool or Ray run (and all of a --train-only run): every model trained (and its
    dataset collected). Returns how many trainings failed."""
    from .jobs import train_job
    bar = progress_bar(total=len(trainings), unit="model", desc="training", enabled=not args.no_progress,
                       dynamic_ncols=True)
    failed = []

    def trained(job, result=None, error=None) -> None:
        bar.update(1)
        if error is not None:  # the job's own run retries the training and reports it
            failed.append(job.job_id)
            tqdm.write(f"warpmb.ablate: training for {job.job_id} FAILED ({type(error).__name__}: {error}); "
                       f"log: {_log(job)}", file=sys.stderr)
        else:
            tqdm.write(f"warpmb.ablate: {job.job_id}: model {result['status']} ({result['wall_s']:.1f} s)",
                       file=sys.stderr)

    running = lambda n: bar.set_postfix(running=n)  # noqa: E731
    if args.backend == "ray":
        _run_ray(trainings, args.address, args.gpu_share, trained, running, fn=train_job)
    elif (args.workers or 1) == 1:
        _run_serial(trainings, trained, running, fn=train_job)
    else:
        _run_pool(trainings, args.train_workers or args.workers, trained, running, fn=train_job)
    bar.close()
    return len(failed)


def _log(job) -> Path:
    from .results import Store
    return Store(job.store).log_path(job.experiment, job.job_id)


def _init_worker(threads: int) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the pool (_run_pool), so a worker does not
    # fail its job and take the next one meanwhile. SIGTERM keeps its default (the parent's terminate()).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch
    torch.set_num_threads(threads)


def _run_serial(todo, finished, running, fn=None) -> None:
    """``fn(job)`` (default run_job) for every job in this process, one after another."""
    from .jobs import run_job
    fn = fn or run_job
    for job in todo:
        running(1)
        try:
            finished(job, fn(job))
        except Exception as e:  # noqa: BLE001 -- reported, the other jobs go on; a rerun retries it
            finished(job, error=e)


def _run_pool(todo, workers: int, finished, running, fn=None) -> None:
    """``fn(job)`` (default run_job) for every job in a pool of spawned processes (each with its own
    CUDA context on the shared device), the CPU's cores split between them."""
    from .jobs import run_job
    fn = fn or run_job
    threads = max(1, (os.cpu_count() or 1) // min(workers, len(todo) or 1))
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=(threads,)) as pool:
        try:
            futures = {pool.submit(fn, j): j for j in todo}
            running(min(workers, len(futures)))
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    finished(job, fut.result())
                except Exception as e:  # noqa: BLE001 -- reported; a rerun retries it
                    finished(job, error=e)
                running(min(workers, sum(not f.done() for f in futures)))
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop now, not after the queued jobs (they resume)
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)  # (joins the terminated workers)
            raise


def _run_ray(todo, address: str | None, gpu_share: float, finished, running, fn=None) -> None:
    """Every job a Ray task running ``fn`` (default run_job); the tasks write their records into the
    (shared) store themselves."""
    import ray

    from .jobs import run_job
    fn = fn or run_job
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, log_to_driver=False)
        if threading.current_thread() is threading.main_thread():  # ray.init installs its own SIGTERM handler
            signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        task = ray.remote(num_cpus=1, num_gpus=gpu_share, max_retries=0)(fn)
        refs = {task.remote(j): j for j in todo}
        pending = list(refs)
        while pending:
            running(len(pending))
            ready, pending = ray.wait(pending, num_returns=1)
            job = refs[ready[0]]
            try:
                result = ray.get(ready[0])
                if fn is run_job and not job.done():
                    raise RuntimeError(f"the Ray task finished but {job.store} has no final record of it: is the "
                                       "store on a filesystem that every node sees?")
                finished(job, result)
            except Exception as e:  # noqa: BLE001 -- reported; a rerun retries it
                finished(job, error=e)
    finally:
        if started:
            ray.shutdown()


if __name__ == "__main__":
    sys.exit(main())
