"""Trains an ensemble dynamics model on a collected dataset and writes a resumable checkpoint.

    python -m warpmb.train --task walker-walk --data data/walker-walk --out runs/walker-det.pt
    python -m warpmb.train --task walker-walk --data data/walker-walk --out runs/walker-stoch.pt --model stoch

Defaults come from the paper's hyperparameter table (``warpmb.config.paper_model``) for the task's
domain and the model type; every flag overrides one entry (``warpmb.config.TrainConfig``).

Training draws, for every member independently, a minibatch of B windows (episode n, start s)
uniformly with replacement from every valid window of the train split at the model time step ``--dt``,
a multiple m of the dataset's base step: H + 1 observations a model step apart and the H model steps'
actions, each the mean of the m base actions the step spans. With ``--window-offsets all`` (the
default) a window may start at every base step, s in [0, K - H m] of an episode of K base steps; with
``first`` only at multiples of m (the data subsampled from offset 0, as before the option; the same at
m = 1). Normalisation statistics are taken over the same model steps. The losses (variance-normalised
multi-step MSE, standardised targets, Gaussian NLL, beta-NLL), the input noise and the horizon
schedule are written out in ``warpmb.losses``.

Adam with the paper's learning rate and batch size. The loss history (mean per ``--log-every``
updates), the checkpoint (``warpmb.checkpoints``) and ``CKPT.losses.json`` are written atomically every
``--checkpoint-every`` updates and at the end; running the same command again continues from the
checkpoint (model, Adam state, random stream, history) and a finished run is not redone. A non-finite
loss stops training (exit code 1) naming the update; the last good checkpoint stays on disk. Usage
errors exit with code 2.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import storage
from .checkpoints import (CHECKPOINT_FORMAT, build_model, list_snapshots, load_checkpoint, losses_path,
                          read_checkpoint, snapshot_path)
from .config import DEFAULT_CHECKPOINT_EVERY, DEFAULT_LOG_EVERY, DEFAULT_UPDATES, TrainConfig, paper_train_config
from .data import WINDOW_OFFSETS, model_step_multiple, step_windows, window_label
from .devices import device_name, resolve_device
from .ensemble import ACTIVATIONS, STD_PARAMS, EnsembleMLP
from .losses import (GraphedUpdate, gather_windows, gradient_update, horizon_at, multistep_loss, sample_input_noise,
                     sample_windows, undone_updates)
from .metrics import STD_FLOOR
from .progress import progress_bar
from .tasks import TASK_NAMES, get_task

__all__ = [  # the trainer, and what callers imported from here before losses, checkpoints and config had their own modules
    "train", "main", "TrainingDiverged", "TrainConfig", "paper_train_config", "DEFAULT_UPDATES",
    "DEFAULT_CHECKPOINT_EVERY", "DEFAULT_LOG_EVERY", "CHECKPOINT_FORMAT", "load_checkpoint", "read_checkpoint",
    "build_model", "losses_path", "snapshot_path", "list_snapshots", "model_step_multiple", "sample_input_noise",
    "horizon_at", "sample_windows", "gather_windows", "multistep_loss", "gradient_update", "undone_updates",
    "GraphedUpdate",
]

_RNG_OFFSET = 0x5EED_0B5  # the batch/noise stream is seeded with seed + this, the init with seed


class TrainingDiverged(RuntimeError):
    """A non-finite loss: training stopped, the last good checkpoint is kept."""


def _dataset_fingerprint(obs: np.ndarray, act: np.ndarray, base_dt: float, task: str, label: str) -> str:
    """The train split's identity in a checkpoint: its base-step arrays and how windows are made of them
    (``label``, warpmb.data.window_label)."""
    h = hashlib.sha256()
    h.update(f"{task}|{base_dt!r}|{obs.shape}|{act.shape}|{label}".encode())
    h.update(np.ascontiguousarray(obs, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(act, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def _floor_std(name: str, std: np.ndarray) -> np.ndarray:
    std = np.asarray(std, dtype=np.float64)
    low = ~(std > STD_FLOOR)
    if low.any():
        print(f"warpmb.train: {name} has {int(low.sum())} dimension(s) with std <= {STD_FLOOR:g} "
              f"(indices {np.flatnonzero(low).tolist()}); using {STD_FLOOR:g} there", file=sys.stderr)
    return np.maximum(std, STD_FLOOR)


def train(cfg: TrainConfig, dataset, out: Path | str, *, device: torch.device | str = "cpu",
          progress: bool = True, stop_after: int | None = None,
          dataset_path: str | None = None, snapshot_every: int | None = None,
          cuda_graph: bool = False, overwrite: bool = False) -> tuple[EnsembleMLP, dict]:
    """Trains (or continues training) ``cfg`` on ``dataset`` and writes the checkpoint ``out``.

    Args:
      cfg: the settings.
      dataset: a warpmb.data.Dataset of cfg.task.
      out: checkpoint path; if it exists it is continued (same settings required) or, if finished, left.
      device: torch device of the model and the data.
      progress: show a tqdm progress bar.
      stop_after: stop (with a checkpoint) after this many updates in total, as if killed there; the
        same call without it continues. For tests and time-sliced jobs.
      dataset_path: recorded in the checkpoint.
      snapshot_every: also keep the model every this many updates (a multiple of cfg.log_every) and
        after the last update, each in its own file ``snapshot_path(out, u)`` (a checkpoint without the
        optimizer and random state, loadable by load_checkpoint), for planner-in-the-loop learning
        curves. A snapshot is written atomically and never changed by later updates.
      cuda_graph: replay each update from a CUDA graph (GraphedUpdate; CUDA only). An execution
        option: a run may be resumed with or without it.
      overwrite: a checkpoint at ``out`` with other settings (or of another dataset) is removed, with its
        snapshots and loss files, and trained again (default: storage.IdentityMismatch). A damaged
        checkpoint is moved aside (storage.set_aside) and trained again either way.

    Returns:
      (model, info): the trained model (on ``device``) and the checkpoint's info as load_checkpoint
      returns it.

    Raises:
      ValueError: dataset of another task, unknown level, dt not a multiple of the base step, episodes
        shorter than the horizon, non-finite data, or a checkpoint at ``out`` with other settings.
      TrainingDiverged: a non-finite loss (the last good checkpoint stays).
    """
    out = Path(out)
    device = torch.device(device)
    task = get_task(cfg.task)
    if snapshot_every is not None and (snapshot_every < 1 or snapshot_every % cfg.log_every):
        raise ValueError(f"--snapshot-every {snapshot_every} must be a positive multiple of --log-every "
                         f"{cfg.log_every}")
    if dataset.task != cfg.task:
        raise ValueError(f"the dataset is of task {dataset.task!r}, not --task {cfg.task!r}")
    if cfg.levels is not None:
        unknown = [lv for lv in cfg.levels if lv not in dataset.levels]
        if unknown:
            raise ValueError(f"--levels {unknown} not in the dataset; it has levels {sorted(dataset.levels)}")
    levels = None if cfg.levels is None else list(cfg.levels)
    m = model_step_multiple(cfg.dt, dataset.base_dt)

    base = dataset.split("train", levels)
    for name, arr in (("observations", base.obs), ("actions", base.actions)):
        bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(1)
        if bad.any():
            raise ValueError(f"the dataset's train split has non-finite {name} in {int(bad.sum())} episode(s) "
                             f"(first: {int(np.flatnonzero(bad)[0])})")
    win = step_windows(base, dataset.base_dt, cfg.dt, cfg.window_offsets)
    n_ep, k_steps = win.n_episodes, win.model_steps
    d_obs, d_act = win.obs.shape[-1], win.actions.shape[-1]
    if (d_obs, d_act) != (task.obs_dim, task.act_dim):
        raise ValueError(f"the dataset has obs {d_obs} / act {d_act} dims, task {cfg.task} has obs "
                         f"{task.obs_dim} / act {task.act_dim}")
    if k_steps < cfg.horizon:
        raise ValueError(f"--horizon {cfg.horizon} needs episodes of >= {cfg.horizon} steps of {cfg.dt} s; "
                         f"the dataset's have {k_steps}")
    fingerprint = _dataset_fingerprint(base.obs, base.actions, dataset.base_dt, cfg.task,
                                       window_label(cfg.window_offsets, m))

    st = win.stats(cfg.dt)
    norm = {
        "obs_mean": np.asarray(st.obs_mean, np.float64), "obs_std": _floor_std("obs_std", st.obs_std),
        "act_mean": np.asarray(st.act_mean, np.float64), "act_std": _floor_std("act_std", st.act_std),
        "delta_mean": np.asarray(st.delta_mean, np.float64), "delta_std": _floor_std("delta_std", st.delta_std),
        "obs_chol": np.asarray(st.obs_chol, np.float64),
    }
    norm_t = {k: torch.tensor(v, dtype=torch.float32) for k, v in norm.items()}

    mc = cfg.model
    spec = dict(obs_dim=d_obs, act_dim=d_act, ensemble_size=mc.ensemble_size, hidden_layers=mc.hidden_layers,
                hidden_units=mc.hidden_units, activation=mc.activation, head=mc.head, dt=float(mc.dt),
                s_min=float(mc.s_min), s_max=float(mc.s_max), std_param=mc.std_param)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = build_model(spec)  # on the CPU: the same init on every device
    model.set_normalization(torch.cat([norm_t["obs_mean"], norm_t["act_mean"]]),
                            torch.cat([norm_t["obs_std"], norm_t["act_std"]]),
                            norm_t["delta_mean"], norm_t["delta_std"])
    model.to(device)
    if cuda_graph and device.type != "cuda":
        raise ValueError(f"--cuda-graph needs a CUDA device, not {device}")
    opt = torch.optim.Adam(model.parameters(), lr=mc.learning_rate, capturable=cuda_graph)
    gen = torch.Generator().manual_seed(cfg.seed + _RNG_OFFSET)
    history: list[dict] = []
    done, train_time, earlier_runs = 0, 0.0, []

    # a damaged checkpoint (truncated, foreign) is moved aside and the training starts again
    ck = storage.read_or_set_aside(out, lambda p: read_checkpoint(p, device))
    if ck is not None:
        old = dict(ck["train"])
        mine = cfg.resume_settings()
        diff = {k: (old.get(k), v) for k, v in mine.items() if old.get(k) != v}
        if not diff and ck["dataset"]["fingerprint"] != fingerprint:
            diff = {"dataset fingerprint": (ck["dataset"]["fingerprint"], fingerprint)}
        if diff and overwrite:
            print(f"warpmb.train: --overwrite: {out} was another training; starting again", file=sys.stderr)
            for f in [out, losses_path(out), out.with_name(out.name + ".losses.png"), *list_snapshots(out).values()]:
                f.unlink(missing_ok=True)
            ck = None
        elif diff:
            what = "; ".join(f"{k}: checkpoint {a!r}, this command {b!r}" for k, (a, b) in diff.items())
            raise storage.IdentityMismatch(f"{out} was trained with other settings ({what}); pass --overwrite to "
                                           "train it again, or use another --out")
    if ck is not None:
        if cfg.schedule and ck["train"]["updates"] != cfg.updates and ck["updates_done"] < cfg.updates:
            raise ValueError(f"{out} was trained with --schedule over {ck['train']['updates']} updates; the "
                             f"schedule cannot be stretched to --updates {cfg.updates}")
        if ck["updates_done"] >= cfg.updates:
            print(f"warpmb.train: {out} is finished ({ck['updates_done']} updates >= {cfg.updates}); "
                  "nothing to do", file=sys.stderr)
            return load_checkpoint(out, device)
        model.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["optimizer"])
        for group in opt.param_groups:  # the checkpoint may come from a run with the other execution mode
            group["capturable"] = cuda_graph
        if not cuda_graph:  # eager Adam keeps its step counts on the host (on the device it would sync per update)
            for state in opt.state.values():
                if torch.is_tensor(state.get("step")):
                    state["step"] = state["step"].cpu()
        gen.set_state(ck["rng"].cpu())
        history, done, train_time = list(ck["history"]), int(ck["updates_done"]), float(ck["train_time_s"])
        earlier_runs = list(ck.get("train_time_runs_s") or [train_time])
        print(f"warpmb.train: resuming {out} at update {done} of {cfg.updates}", file=sys.stderr)

    obs_t = torch.tensor(win.obs, dtype=torch.float32, device=device)  # the rows (at the base step for 'all')
    act_t = torch.tensor(win.actions, dtype=torch.float32, device=device)
    chol = norm_t["obs_chol"]  # noise is drawn on the CPU from ``gen`` (the same stream on every device)
    if cfg.model_type == "det":
        w = 1.0 / (norm["obs_std"] ** 2) if not cfg.standardize else 1.0 / (cfg.dt * norm["delta_std"]) ** 2
        state_weight = torch.tensor(w, dtype=torch.float32, device=device)
    else:
        state_weight = None
    e, b, lam = mc.ensemble_size, mc.batch_size, mc.input_noise
    # The loss is passed by its name here, so that replacing warpmb.train.multistep_loss (as tests do to
    # poison or kill a run) reaches the update.
    graphed = (GraphedUpdate(model, opt, obs_t, act_t, state_weight, e, b, lam > 0, cfg.nll_beta, win.stride,
                             loss_fn=multistep_loss) if cuda_graph else None)
    end = cfg.updates if stop_after is None else min(cfg.updates, max(stop_after, done))

    def state(n_done: int) -> dict:
        return {
            "format": CHECKPOINT_FORMAT, "task": cfg.task, "dt": float(cfg.dt), "model": spec,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "normalization": norm_t, "train": cfg.to_dict(), "updates_done": n_done,
            "finished": n_done >= cfg.updates, "history": history, "optimizer": opt.state_dict(),
            "rng": gen.get_state(), "train_time_s": train_time,
            "train_time_runs_s": [*earlier_runs, train_time - sum(earlier_runs)],
            "dataset": {"path": dataset_path, "fingerprint": fingerprint, "base_dt": float(dataset.base_dt),
                        "levels": sorted(dataset.levels) if levels is None else levels,
                        "n_train_episodes": int(n_ep), "steps_per_episode": int(k_steps),
                        "window_offsets": cfg.window_offsets},
            "versions": storage.versions(), "device": str(device), "device_name": device_name(device),
        }

    plotted = -PLOT_EVERY_S  # monotonic time of the last loss figure

    def save(n_done: int) -> None:
        nonlocal plotted
        storage.save_torch(out, state(n_done))
        storage.write_json(losses_path(out), {"task": cfg.task, "model_type": cfg.model_type,
                                              "updates_done": n_done, "loss": "mean over members",
                                              "history": history})
        if n_done == end or time.monotonic() - plotted >= PLOT_EVERY_S:
            _plot_losses(out, history)
            plotted = time.monotonic()

    bar = progress_bar(total=cfg.updates, initial=done, desc=f"train {cfg.task} {cfg.model_type}", unit="upd",
                       enabled=progress, mininterval=1.0)
    u = done
    while u < end:
        chunk_end = min(end, (u // cfg.log_every + 1) * cfg.log_every)
        t0 = time.perf_counter()
        losses, horizons = [], []
        for uu in range(u, chunk_end):
            h = horizon_at(uu, cfg.horizon, cfg.updates, cfg.schedule)
            ep, st_idx = sample_windows(n_ep, win.n_rows - 1, h, e, b, gen, stride=win.stride)
            noise = sample_input_noise(chol, lam, (e, b), gen) if lam > 0 else None
            if graphed is not None:
                losses.append(graphed(h, ep, st_idx, noise))
            else:
                losses.append(gradient_update(model, opt, obs_t, act_t, ep.to(device), st_idx.to(device), h,
                                              state_weight=state_weight, nll_beta=cfg.nll_beta,
                                              noise=None if noise is None else noise.to(device), stride=win.stride,
                                              loss_fn=multistep_loss))
            horizons.append(h)
        lc = torch.stack(losses).cpu().double()  # (n, E): one synchronisation per record
        train_time += time.perf_counter() - t0
        finite = torch.isfinite(lc).all(1)
        if not bool(finite.all()):
            first = int(torch.nonzero(~finite)[0, 0])
            bad_u = u + first + 1
            last = _last_good(out)
            kept = (f"the last good checkpoint {out} (update {last}) is kept" if last is not None
                    else f"no checkpoint was written before it (the first was due at update "
                         f"{min(cfg.checkpoint_every, cfg.updates)}); {out} does not exist")
            bar.close()
            raise TrainingDiverged(
                f"training stopped: non-finite loss at update {bad_u} (per-member losses "
                f"{[float(x) for x in lc[first]]}, horizon {horizons[first]}); {kept}. Lower --lr, or check "
                "the data.")
        u = chunk_end
        history.append({"update": u, "loss": float(lc.mean()), "loss_members": lc.mean(0).tolist(),
                        "horizon": horizons[-1], "n": int(lc.shape[0])})
        bar.update(len(losses))
        bar.set_postfix(loss=f"{history[-1]['loss']:.4g}", H=horizons[-1])
        if snapshot_every is not None and (u % snapshot_every == 0 or u == cfg.updates):
            snap = {k: v for k, v in state(u).items() if k not in ("optimizer", "rng")}
            storage.save_torch(snapshot_path(out, u), dict(snap, snapshot=True))
        if u % cfg.checkpoint_every == 0 or u == end:
            save(u)
    bar.close()
    if done == end and not out.exists():
        save(done)
    return model, load_checkpoint(out, "cpu")[1]


def _last_good(out: Path) -> int | None:
    try:
        return int(read_checkpoint(out, "cpu")["updates_done"])
    except (FileNotFoundError, ValueError):
        return None


PLOT_EVERY_S = 30.0
"""Between two checkpoints of one training run the loss figure is redrawn at most this often (and at
the run's end): a figure costs ~0.2 s, more than many short runs' checkpoints apart."""


def _plot_losses(out: Path, history: list[dict]) -> None:
    """CKPT.losses.png when matplotlib is importable; nothing otherwise."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["update"] for r in history], [r["loss"] for r in history])
    ax.set_xlabel("update")
    ax.set_ylabel("training loss (mean over members)")
    if all(r["loss"] > 0 for r in history):
        ax.set_yscale("log")
    fig.subplots_adjust(left=0.15, right=0.97, bottom=0.12, top=0.96)  # (tight_layout's share of a figure: half)
    storage.atomic_write(out.with_name(out.name + ".losses.png"), lambda f: fig.savefig(f, format="png"))
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# Command line


def _levels(text: str) -> list[int]:
    try:
        return [int(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--levels {text!r}: give integers, e.g. 0,1,2") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of {', '.join(TASK_NAMES)}")
    p.add_argument("--data", required=True, type=Path, help="dataset directory/file (warpmb.data.Dataset.load)")
    p.add_argument("--out", required=True, type=Path, help="checkpoint path (continued if it exists)")
    p.add_argument("--model", default="det", help="det (MSE) or stoch (Gaussian NLL); default det")
    p.add_argument("--ensemble", type=int, default=None, help="members (paper: 5)")
    p.add_argument("--horizon", type=int, default=None, help="multi-step loss horizon H (paper: per task)")
    p.add_argument("--schedule", action="store_true", help="grow the horizon linearly from 1 to H")
    p.add_argument("--noise", type=float, default=None, help="input noise lambda (paper: per task)")
    p.add_argument("--dt", type=float, default=None, help="model time step [s], a multiple of the base step")
    p.add_argument("--updates", type=int, default=None, help=f"gradient updates (default {DEFAULT_UPDATES})")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    p.add_argument("--hidden-layers", type=int, default=None)
    p.add_argument("--hidden-units", type=int, default=None)
    p.add_argument("--activation", default=None, help=f"one of {', '.join(ACTIVATIONS)}")
    p.add_argument("--standardize", action="store_true",
                   help="det: train on standardised derivative targets instead of the variance-normalised MSE")
    p.add_argument("--s-min", type=float, default=None, help="stoch: lower std bound (normalised units)")
    p.add_argument("--s-max", type=float, default=None,
                   help="stoch: upper std bound (normalised units; with --std-param std the soft clamp's supremum "
                        "is s_min + softplus(s_max - s_min), never below s_min + log 2)")
    p.add_argument("--std-param", default=None, choices=STD_PARAMS,
                   help="stoch: what the head's std units predict: std (the default; every earlier run) or log-std "
                        "(PETS's: bounded in log space, so the supremum is s_min + s_max and a tight --s-max holds)")
    p.add_argument("--nll-beta", type=float, default=None,
                   help="stoch: beta of the beta-NLL in [0, 1] (default 0, the paper's NLL)")
    p.add_argument("--levels", type=_levels, default=None, help="dataset levels, e.g. 0,1,2 (default all)")
    p.add_argument("--window-offsets", default=None, choices=WINDOW_OFFSETS,
                   help="where windows start when a model step spans m > 1 base steps: all (every base step, "
                        "the default) or first (multiples of m only, as runs before the option)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"updates between checkpoints (default {DEFAULT_CHECKPOINT_EVERY})")
    p.add_argument("--log-every", type=int, default=None,
                   help=f"updates per loss-history record (default {DEFAULT_LOG_EVERY})")
    p.add_argument("--snapshot-every", type=int, default=None,
                   help="also keep the model every N updates in CKPT.u<N>.pt (for learning curves)")
    p.add_argument("--cuda-graph", action="store_true",
                   help="replay each update from a CUDA graph (CUDA only; far less host work per update)")
    p.add_argument("--overwrite", action="store_true",
                   help="train again over a checkpoint at --out with other settings (default: refuse, exit 2)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        log_every = args.log_every or DEFAULT_LOG_EVERY
        ckpt_every = args.checkpoint_every
        if ckpt_every is None:
            ckpt_every = max(log_every, DEFAULT_CHECKPOINT_EVERY // log_every * log_every)
        cfg = paper_train_config(
            args.task, args.model, ensemble_size=args.ensemble, horizon=args.horizon, schedule=args.schedule,
            input_noise=args.noise, dt=args.dt, updates=args.updates, batch_size=args.batch_size,
            learning_rate=args.lr, hidden_layers=args.hidden_layers, hidden_units=args.hidden_units,
            activation=args.activation, standardize=args.standardize, s_min=args.s_min, s_max=args.s_max,
            std_param=args.std_param, nll_beta=args.nll_beta,
            levels=None if args.levels is None else tuple(args.levels), seed=args.seed,
            window_offsets=args.window_offsets, checkpoint_every=ckpt_every, log_every=log_every)
        if args.out.is_dir():
            raise ValueError(f"--out {args.out} is a folder; give the checkpoint's file name, e.g. {args.out / 'model.pt'}")
        storage.check_out_folder(args.out.parent, "the folder of --out")
        device = resolve_device(args.device)
        if args.cuda_graph and device.type != "cuda":
            raise ValueError(f"--cuda-graph needs CUDA; this run is on {device}")
        from .data import Dataset
        try:
            dataset = Dataset.load(args.data, task=cfg.task)
        except FileNotFoundError as e:
            raise ValueError(f"--data {args.data}: {e}") from None
    except ValueError as e:
        p.error(str(e))
    try:
        _, info = train(cfg, dataset, args.out, device=device, progress=not args.no_progress,
                     dataset_path=str(args.data), snapshot_every=args.snapshot_every, cuda_graph=args.cuda_graph,
                     overwrite=args.overwrite)
    except ValueError as e:
        p.error(str(e))
    except TrainingDiverged as e:
        print(f"warpmb.train: {e}", file=sys.stderr)
        return 1
    last = info["history"][-1] if info["history"] else {}
    print(json.dumps({"task": info["task"], "out": str(args.out), "updates_done": info["updates_done"],
                      "final_loss": last.get("loss"), "train_time_s": round(info["train_time_s"], 2),
                      "device": info["device"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
