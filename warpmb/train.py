"""Trains an ensemble dynamics model on a collected dataset and writes a resumable checkpoint.

    python -m warpmb.train --task walker-walk --data data/walker-walk --out runs/walker-det.pt
    python -m warpmb.train --task walker-walk --data data/walker-walk --out runs/walker-stoch.pt --model stoch

Defaults come from the paper's hyperparameter table (``warpmb.config.paper_model``) for the task's
domain and the model type; every flag overrides one entry.

The model (``warpmb.ensemble.EnsembleMLP``) predicts the derivative f(x, u) and steps
x' = x + dt * f(x, u). Training draws, for every member independently, a minibatch of B windows
(episode n, start t) uniformly with replacement from the train split at the model time step
(``--dt``, a multiple of the dataset's base step): x_t ... x_{t+H} and u_t ... u_{t+H-1}. So every
member sees its own minibatch order and composition; the members' different initialisations come from
``EnsembleMLP``. Per member e the loss of one minibatch is (b the window, d the dimension, D dims):

  rollout      x^_0 = x_0,  x^_{i+1} = x^_i + dt * f(x^_i + n_i, u_i),  n_0 = lambda * L_D * omega,
               n_i = 0 for i > 0, omega ~ N(0, I) per window and member, L_D the Cholesky factor of the
               train split's observation covariance (the noise enters the network input of the first
               step only, the Euler step starts from the clean x_0, as the paper's equation writes it).

  det (default, the paper's variance-normalised MSE of the predicted next observation):
      L_e = 1/(H B D) sum_{i=1..H} sum_b sum_d (x_{i,d} - x^_{i,d})^2 / var_D[d]
      with var_D the per-dimension variance of the observations (train split). H = 1 is the 1-step
      loss (x^_1 - x_1 = dt * (f - Delta) with Delta = (x_1 - x_0) / dt).

  det --standardize (standardised derivative targets):
      L_e = 1/(H B D) sum_{i,b,d} (x_{i,d} - x^_{i,d})^2 / (dt * std_Delta[d])^2
      with std_Delta the per-dimension std of the derivative targets Delta. For H = 1 this is exactly
      the MSE of the standardised derivative, ((Delta - mu_Delta) - (f - mu_Delta))^2 / std_Delta^2;
      for H > 1 it measures the fed-back state error in the same units.

  stoch (Gaussian head, the 1-step negative log-likelihood with the softplus-bounded std):
      L_e = 1/(H B D) sum_{i,b,d} [ 0.5 z^2 + log(sigma / std_Delta) + 0.5 log(2 pi) ],
      z = (Delta^_i - mu) / sigma,  Delta^_i = (x_{i+1} - x^_i) / dt,  mu, sigma = model(x^_i + n_i, u_i),
      x^_{i+1} = x^_i + dt * mu (the mean is fed back). With H = 1 (the paper) this is the ordinary
      1-step NLL of Delta = (x_1 - x_0) / dt in the model's normalised output units (sigma / std_Delta
      is the bounded std of EnsembleMLP before de-normalisation); H > 1 is the NLL of each observed
      next observation given the fed-back mean.

  stoch --nll-beta BETA (beta-NLL, Seitzer et al., ICLR 2022; beyond the paper): each term of the NLL
      above weighted by sg[(sigma / std_Delta)^(2 beta)] (sg: no gradient through the weight). beta = 0
      is the NLL; at beta = 1 the mean's gradient is that of 0.5 ((Delta^_i - mu) / std_Delta)^2, as if
      the std were not there, so a dimension the head calls noise (std at its bound) is still fitted.

  The optimised quantity is sum_e L_e (each member's gradient is its own loss's); the history
  records the mean over members. With ``--schedule`` the horizon of update u (0-based) of U is
  h(u) = min(H, 1 + floor(H * u / U)): every horizon 1 ... H is trained for U / H updates, in order.

Adam with the paper's learning rate and batch size. The loss history (mean per ``--log-every``
updates), the checkpoint and ``CKPT.losses.json`` are written atomically every
``--checkpoint-every`` updates and at the end; running the same command again continues from the
checkpoint (model, Adam state, random stream, history) and a finished run is not redone. A non-finite
loss stops training (exit code 1) naming the update; the last good checkpoint stays on disk. Usage
errors exit with code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from . import storage
from .config import MODEL_TYPES, paper_model
from .data import ACTION_LABEL
from .devices import device_name, resolve_device
from .ensemble import ACTIVATIONS, HIDDEN_LAYERS_RANGE, HIDDEN_UNITS_RANGE, EnsembleMLP
from .metrics import STD_FLOOR
from .tasks import TASK_NAMES, get_task

CHECKPOINT_FORMAT = "warpmb.train/1"
DEFAULT_UPDATES = 100_000
"""Gradient updates when ``--updates`` is not given (the paper does not state its number)."""
DEFAULT_CHECKPOINT_EVERY = 1000
DEFAULT_LOG_EVERY = 100

_RNG_OFFSET = 0x5EED_0B5  # the batch/noise stream is seeded with seed + this, the init with seed


class TrainingDiverged(RuntimeError):
    """A non-finite loss: training stopped, the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainConfig:
    """What is trained and how; validated on construction (ValueError naming the value)."""

    task: str
    """Task name, one of warpmb.tasks.TASK_NAMES."""
    model_type: str
    """'det' (deterministic head, MSE) or 'stoch' (Gaussian head, NLL)."""
    hidden_layers: int
    hidden_units: int
    activation: str
    dt: float
    """Model time step [s], a multiple of the dataset's base step."""
    learning_rate: float
    batch_size: int
    """Windows per member per update."""
    horizon: int
    """H of the multi-step loss (1 = 1-step loss)."""
    ensemble_size: int
    input_noise: float
    """lambda of the input noise lambda * L_D * omega."""
    updates: int
    """Total gradient updates."""
    schedule: bool = False
    """Grow the horizon linearly from 1 to H over the updates."""
    standardize: bool = False
    """det only: standardised derivative targets instead of the variance-normalised MSE."""
    seed: int = 0
    levels: tuple[int, ...] | None = None
    """Dataset levels trained on (None: all)."""
    s_min: float = 1e-3
    """Lower std bound of the Gaussian head (normalised output units)."""
    s_max: float = 1.0
    """Upper std bound of the Gaussian head (normalised output units)."""
    nll_beta: float = 0.0
    """stoch only: beta of the beta-NLL, in [0, 1] (0: the paper's NLL)."""
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    log_every: int = DEFAULT_LOG_EVERY
    """Updates per loss-history record (a divisor of checkpoint_every)."""

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; known tasks: {', '.join(TASK_NAMES)}")
        if self.model_type not in MODEL_TYPES:
            raise ValueError(f"--model {self.model_type!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
        for name in ("horizon", "ensemble_size", "updates", "batch_size", "hidden_layers", "hidden_units",
                     "checkpoint_every", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--{_flag(name)} {v!r} is not allowed; it must be an integer >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"--activation {self.activation!r} is not known; allowed: {', '.join(ACTIVATIONS)}")
        for name in ("dt", "learning_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"--{_flag(name)} {v!r} is not allowed; it must be a finite number > 0")
        if not (isinstance(self.input_noise, (int, float)) and math.isfinite(self.input_noise)
                and self.input_noise >= 0):
            raise ValueError(f"--noise {self.input_noise!r} is not allowed; it must be a finite number >= 0")
        if not (isinstance(self.nll_beta, (int, float)) and not isinstance(self.nll_beta, bool)
                and 0 <= self.nll_beta <= 1):
            raise ValueError(f"--nll-beta {self.nll_beta!r} is not allowed; it must be a number in [0, 1]")
        if self.nll_beta and self.model_type != "stoch":
            raise ValueError(f"--nll-beta {self.nll_beta:g} applies to --model stoch only (the deterministic "
                             "head has no NLL)")
        if self.standardize and self.model_type != "det":
            raise ValueError("--standardize applies to --model det only (the Gaussian NLL is already in "
                             "standardised units)")
        if self.seed < 0:
            raise ValueError(f"--seed {self.seed} is not allowed; it must be >= 0")
        if self.checkpoint_every % self.log_every:
            raise ValueError(f"--checkpoint-every {self.checkpoint_every} must be a multiple of "
                             f"--log-every {self.log_every}")
        if self.levels is not None and (len(self.levels) == 0 or len(set(self.levels)) != len(self.levels)):
            raise ValueError(f"--levels {self.levels!r}: give distinct levels, e.g. 0,1,2")
        lo, hi = HIDDEN_LAYERS_RANGE
        if not lo <= self.hidden_layers <= hi:
            raise ValueError(f"--hidden-layers {self.hidden_layers} is not allowed; it must be in [{lo}, {hi}]")
        lo, hi = HIDDEN_UNITS_RANGE
        if not lo <= self.hidden_units <= hi:
            raise ValueError(f"--hidden-units {self.hidden_units} is not allowed; it must be in [{lo}, {hi}]")
        if not (math.isfinite(self.s_min) and self.s_min > 0 and math.isfinite(self.s_max)
                and self.s_max > self.s_min):
            raise ValueError(f"--s-min {self.s_min} / --s-max {self.s_max} are not allowed; they must be "
                             "finite with 0 < s_min < s_max")

    @property
    def head(self) -> str:
        return "deterministic" if self.model_type == "det" else "gaussian"

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values; a zero nll_beta (the paper's NLL) is left out, so the settings hashes
        and checkpoints of runs from before the option stay valid."""
        d = storage.settings_dict(self, added_later=("nll_beta",))
        d["levels"] = None if self.levels is None else list(self.levels)
        return d

    def resume_settings(self) -> dict[str, Any]:
        """The settings a checkpoint must share with the command that continues it."""
        d = self.to_dict()
        for k in ("updates", "checkpoint_every"):
            d.pop(k)
        return d


def _flag(name: str) -> str:
    return {"ensemble_size": "ensemble", "learning_rate": "lr", "input_noise": "noise"}.get(name, name).replace("_", "-")


def paper_train_config(task: str, model_type: str = "det", **overrides: Any) -> TrainConfig:
    """The paper's settings for ``task``'s domain and ``model_type``, with ``overrides`` (None = keep)."""
    if task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASK_NAMES)}")
    if model_type not in MODEL_TYPES:
        raise ValueError(f"--model {model_type!r} is not known; allowed: {', '.join(MODEL_TYPES)}")
    m = paper_model(get_task(task).domain, model_type)
    base = dict(task=task, model_type=model_type, hidden_layers=m.hidden_layers, hidden_units=m.hidden_units,
                activation=m.activation, dt=m.dt, learning_rate=m.learning_rate, batch_size=m.batch_size,
                horizon=m.multistep_horizon, ensemble_size=m.ensemble_size, input_noise=m.input_noise,
                updates=DEFAULT_UPDATES)
    base.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**base)


# --------------------------------------------------------------------------------------------------
# The pieces of one update (public so that tests can check them one by one)


def sample_input_noise(chol: torch.Tensor, lam: float, shape: tuple[int, ...],
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """lambda * L_D * omega with omega ~ N(0, I): noise of covariance lambda^2 * L_D L_D^T = lambda^2 Sigma_D.

    Args:
      chol: (D, D) lower-triangular Cholesky factor L_D of the observation covariance.
      lam: noise amplitude lambda >= 0.
      shape: leading shape, e.g. (E, B).
      generator: torch generator on chol's device (or None for the global one).

    Returns:
      (*shape, D) noise, same dtype and device as chol.
    """
    d = chol.shape[-1]
    omega = torch.randn((*shape, d), generator=generator, dtype=chol.dtype, device=chol.device)
    return lam * omega @ chol.T


def horizon_at(update: int, horizon: int, updates: int, schedule: bool) -> int:
    """The multi-step horizon of update ``update`` (0-based) of ``updates``.

    Without schedule it is ``horizon``; with it h = min(H, 1 + floor(H * update / updates)), so the
    horizons 1, 2, ..., H each last updates / H updates, in order (linear growth from 1 to H).
    """
    if not schedule:
        return horizon
    return min(horizon, 1 + (horizon * update) // updates)


def sample_windows(n_episodes: int, n_steps: int, horizon: int, ensemble: int, batch: int,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Independent uniform draws (with replacement) of windows per member.

    Args:
      n_episodes: N episodes; n_steps: K model steps per episode (K + 1 observations).
      horizon: H steps per window (start t in [0, K - H]).

    Returns:
      episode (E, B) and start (E, B) int64 indices (CPU); member e trains on row e.
    """
    if n_steps < horizon:
        raise ValueError(f"windows of {horizon} steps need episodes of >= {horizon} model steps, got {n_steps}")
    ep = torch.randint(n_episodes, (ensemble, batch), generator=generator)
    t = torch.randint(n_steps - horizon + 1, (ensemble, batch), generator=generator)
    return ep, t


def gather_windows(obs: torch.Tensor, act: torch.Tensor, episode: torch.Tensor, start: torch.Tensor,
                   horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """obs (N, K+1, D), act (N, K, A), indices (E, B) -> windows (E, B, H+1, D) and (E, B, H, A)."""
    steps = torch.arange(horizon + 1, device=obs.device)
    t = start[..., None] + steps
    return obs[episode[..., None], t], act[episode[..., None], t[..., :-1]]


def multistep_loss(model: EnsembleMLP, obs_w: torch.Tensor, act_w: torch.Tensor, *,
                   state_weight: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                   nll_beta: float = 0.0) -> torch.Tensor:
    """Per-member loss over H fed-back steps (the module docstring gives the formulas).

    Args:
      model: the ensemble (E members, time step model.dt).
      obs_w: (E, B, H+1, D) observed windows; act_w: (E, B, H, A) their actions.
      state_weight: (D,) per-dimension weight of the squared state error for the deterministic head:
        1 / var_D (variance-normalised MSE) or 1 / (dt * std_Delta)^2 (standardised). Ignored by
        the Gaussian head (its NLL is in the model's normalised units).
      noise: (E, B, D) input noise added to the network input of the first step, or None.
      nll_beta: the Gaussian head's beta-NLL weight exponent (0: the NLL).

    Returns:
      (E,) mean over steps, windows and dimensions of each member's loss.
    """
    dt = model.dt
    h = act_w.shape[2]
    x = obs_w[:, :, 0]
    per_step = []
    for i in range(h):
        x_in = x + noise if (i == 0 and noise is not None) else x
        mean, std = model(x_in, act_w[:, :, i])
        target = obs_w[:, :, i + 1]
        if std is None:
            x = x + dt * mean
            err = (target - x).square()
            if state_weight is not None:
                err = err * state_weight
            per_step.append(err.mean(dim=(1, 2)))
        else:
            z = ((target - x) / dt - mean) / std
            std_n = std / model.out_std
            nll = 0.5 * z.square() + torch.log(std_n) + 0.5 * math.log(2 * math.pi)
            if nll_beta:
                nll = nll * std_n.detach().pow(2 * nll_beta)
            per_step.append(nll.mean(dim=(1, 2)))
            x = x + dt * mean
    return torch.stack(per_step).mean(0)


def gradient_update(model: EnsembleMLP, opt: torch.optim.Optimizer, obs: torch.Tensor, act: torch.Tensor,
                    episode: torch.Tensor, start: torch.Tensor, h: int, *, state_weight: torch.Tensor | None = None,
                    noise: torch.Tensor | None = None, nll_beta: float = 0.0) -> torch.Tensor:
    """One update on the windows (episode, start) (E, B) of h steps of obs (N, K+1, D) / act (N, K, A):
    the multi-step loss, backward, an optimizer step. Returns the (E,) per-member losses (detached)."""
    opt.zero_grad(set_to_none=True)
    obs_w, act_w = gather_windows(obs, act, episode, start, h)
    loss_e = multistep_loss(model, obs_w, act_w, state_weight=state_weight, noise=noise, nll_beta=nll_beta)
    loss_e.sum().backward()
    opt.step()
    return loss_e.detach()


@contextlib.contextmanager
def undone_updates(model: torch.nn.Module, opt: torch.optim.Optimizer):
    """Puts the parameters and the optimizer's state back in place on exit, so updates made inside
    leave no trace (state created inside is reset to a fresh Adam state: step 0, zero moments). The
    tensors keep their identity, as a captured CUDA graph needs."""
    params = [p.detach().clone() for p in model.parameters()]
    state = {id(p): {k: v.clone() for k, v in opt.state[p].items()} if p in opt.state else None
             for p in model.parameters()}
    try:
        yield
    finally:
        with torch.no_grad():
            for p, saved in zip(model.parameters(), params):
                p.copy_(saved)
            for p in model.parameters():
                old = state[id(p)]
                for k, v in opt.state[p].items():
                    if not torch.is_tensor(v):
                        continue
                    if old is None:
                        v.zero_()
                    else:
                        v.copy_(old[k])


class GraphedUpdate:
    """One update (gather the windows, multi-step loss, backward, Adam step) replayed from a CUDA graph.

    The host then only draws the indices and noise (the same CPU random stream as the eager loop) and
    copies them into static device tensors, instead of launching ~10^3 small kernels per update. One
    graph for the current horizon (the schedule grows it; a new horizon replaces the graph). Capturing needs warm-up updates; they run on the
    current batch and are undone afterwards (parameters and Adam state restored in place), so the
    sequence of updates is the eager loop's. The optimizer must be Adam(capturable=True).

    Args:
      obs: (N, K+1, D) and act: (N, K, A) training episodes on the CUDA device; e, b: members, batch.
    """

    def __init__(self, model: EnsembleMLP, opt: torch.optim.Optimizer, obs: torch.Tensor, act: torch.Tensor,
                 state_weight: torch.Tensor | None, e: int, b: int, with_noise: bool, nll_beta: float = 0.0):
        if obs.device.type != "cuda":
            raise ValueError(f"CUDA-graph training needs CUDA; the data is on {obs.device}")
        self.model, self.opt, self.obs, self.act, self.state_weight = model, opt, obs, act, state_weight
        self.nll_beta = nll_beta
        self.episode = torch.zeros((e, b), dtype=torch.long, device=obs.device)
        self.start = torch.zeros((e, b), dtype=torch.long, device=obs.device)
        self.noise = torch.zeros((e, b, obs.shape[-1]), device=obs.device) if with_noise else None
        self._graphs: dict[int, tuple[torch.cuda.CUDAGraph, torch.Tensor]] = {}

    def _update(self, h: int) -> torch.Tensor:
        return gradient_update(self.model, self.opt, self.obs, self.act, self.episode, self.start, h,
                               state_weight=self.state_weight, noise=self.noise, nll_beta=self.nll_beta)

    def _capture(self, h: int) -> tuple[torch.cuda.CUDAGraph, torch.Tensor]:
        with undone_updates(self.model, self.opt):  # the warm-up updates leave no trace; capturing runs nothing
            side = torch.cuda.Stream(self.obs.device)
            side.wait_stream(torch.cuda.current_stream(self.obs.device))
            with torch.cuda.stream(side):
                for _ in range(3):
                    self._update(h)
            torch.cuda.current_stream(self.obs.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            self.opt.zero_grad(set_to_none=True)  # backward in the capture then writes graph-owned grads
            with torch.cuda.graph(graph):
                loss = self._update(h)
        return graph, loss

    def __call__(self, h: int, episode: torch.Tensor, start: torch.Tensor,
                 noise: torch.Tensor | None) -> torch.Tensor:
        """Runs one update on windows (episode, start) (E, B) of h steps; returns the (E,) losses."""
        self.episode.copy_(episode, non_blocking=True)
        self.start.copy_(start, non_blocking=True)
        if self.noise is not None:
            self.noise.copy_(noise, non_blocking=True)
        if h not in self._graphs:
            self._graphs.clear()  # the horizon only grows (schedule): free the old graph's memory pool
            self._graphs[h] = self._capture(h)
        graph, loss = self._graphs[h]
        graph.replay()
        return loss.clone()


# --------------------------------------------------------------------------------------------------
# Checkpoints


def losses_path(ckpt: Path) -> Path:
    """The loss-curve file next to a checkpoint: CKPT.losses.json."""
    ckpt = Path(ckpt)
    return ckpt.with_name(ckpt.name + ".losses.json")


def snapshot_path(ckpt: Path, updates: int) -> Path:
    """The snapshot of checkpoint ``ckpt`` after ``updates`` updates: CKPT.u<updates>.pt."""
    ckpt = Path(ckpt)
    return ckpt.with_name(f"{ckpt.name}.u{updates:08d}.pt")


def list_snapshots(ckpt: Path) -> dict[int, Path]:
    """The snapshots of ``ckpt`` on disk, by update count (ascending)."""
    ckpt = Path(ckpt)
    found = {}
    for p in ckpt.parent.glob(f"{ckpt.name}.u*.pt"):
        tail = p.name[len(ckpt.name) + 2:-3]
        if tail.isdigit():
            found[int(tail)] = p
    return dict(sorted(found.items()))


def _read_checkpoint(path: Path, device: torch.device | str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which and why
        raise ValueError(f"{path} is not a readable warpmb checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a warpmb training checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    return ck


def _build_model(spec: dict) -> EnsembleMLP:
    return EnsembleMLP(spec["obs_dim"], spec["act_dim"], ensemble_size=spec["ensemble_size"],
                       hidden_layers=spec["hidden_layers"], hidden_units=spec["hidden_units"],
                       activation=spec["activation"], head=spec["head"], dt=spec["dt"],
                       s_min=spec["s_min"], s_max=spec["s_max"])


def load_checkpoint(path: Path | str, device: torch.device | str = "cpu") -> tuple[EnsembleMLP, dict]:
    """The trained model of a checkpoint, on ``device``, and what is known about it.

    Returns:
      model: the EnsembleMLP with its weights and normalisation buffers.
      info: task, dt, model (constructor arguments), normalization (numpy arrays: obs_mean, obs_std,
        act_mean, act_std, delta_mean, delta_std, obs_chol), obs_var (= obs_std^2, for
        warpmb.metrics.multistep_mse), train (TrainConfig as a dict), updates_done, finished, history,
        dataset, versions, device, device_name, train_time_s.

    Raises:
      FileNotFoundError: no file; ValueError: not a (complete) warpmb checkpoint.
    """
    ck = _read_checkpoint(path, device)
    model = _build_model(ck["model"]).to(device)
    model.load_state_dict(ck["state_dict"])
    info = {k: v for k, v in ck.items() if k not in ("state_dict", "optimizer", "rng", "format")}
    info["normalization"] = {k: v.cpu().numpy() for k, v in ck["normalization"].items()}
    info["obs_var"] = info["normalization"]["obs_std"].astype(np.float64) ** 2
    return model, info


# --------------------------------------------------------------------------------------------------
# Training


def _dataset_fingerprint(obs: np.ndarray, act: np.ndarray, base_dt: float, task: str) -> str:
    h = hashlib.sha256()
    h.update(f"{task}|{base_dt!r}|{obs.shape}|{act.shape}|{ACTION_LABEL}".encode())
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


def model_step_multiple(dt: float, base_dt: float) -> int:
    """m with dt = m * base_dt; ValueError naming both when dt is not a positive multiple of base_dt."""
    m = round(dt / base_dt)
    if m < 1 or abs(m * base_dt - dt) > 1e-9 * max(1.0, dt):
        k = [round(base_dt * i, 10) for i in range(1, 6)]
        raise ValueError(f"--dt {dt} s is not a multiple of the dataset's base step {base_dt} s; "
                         f"allowed: {', '.join(map(str, k))}, ... s")
    return m


def train(cfg: TrainConfig, dataset, out: Path | str, *, device: torch.device | str = "cpu",
          progress: bool = True, stop_after: int | None = None,
          dataset_path: str | None = None, snapshot_every: int | None = None,
          cuda_graph: bool = False) -> tuple[EnsembleMLP, dict]:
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

    Returns:
      (model, info): the trained model (on ``device``) and the checkpoint's info as load_checkpoint
      returns it.

    Raises:
      ValueError: dataset of another task, unknown level, dt not a multiple of the base step, episodes
        shorter than the horizon, non-finite data, or a checkpoint at ``out`` with other settings.
      TrainingDiverged: a non-finite loss (the last good checkpoint stays).
    """
    from .data import subsample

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
    model_step_multiple(cfg.dt, dataset.base_dt)

    base = dataset.split("train", levels)
    for name, arr in (("observations", base.obs), ("actions", base.actions)):
        bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(1)
        if bad.any():
            raise ValueError(f"the dataset's train split has non-finite {name} in {int(bad.sum())} episode(s) "
                             f"(first: {int(np.flatnonzero(bad)[0])})")
    eps = subsample(base, dataset.base_dt, cfg.dt)
    n_ep, k_steps = eps.actions.shape[:2]
    d_obs, d_act = eps.obs.shape[-1], eps.actions.shape[-1]
    if (d_obs, d_act) != (task.obs_dim, task.act_dim):
        raise ValueError(f"the dataset has obs {d_obs} / act {d_act} dims, task {cfg.task} has obs "
                         f"{task.obs_dim} / act {task.act_dim}")
    if k_steps < cfg.horizon:
        raise ValueError(f"--horizon {cfg.horizon} needs episodes of >= {cfg.horizon} steps of {cfg.dt} s; "
                         f"the dataset's have {k_steps}")
    fingerprint = _dataset_fingerprint(base.obs, base.actions, dataset.base_dt, cfg.task)

    st = dataset.stats(cfg.dt, levels)
    norm = {
        "obs_mean": np.asarray(st.obs_mean, np.float64), "obs_std": _floor_std("obs_std", st.obs_std),
        "act_mean": np.asarray(st.act_mean, np.float64), "act_std": _floor_std("act_std", st.act_std),
        "delta_mean": np.asarray(st.delta_mean, np.float64), "delta_std": _floor_std("delta_std", st.delta_std),
        "obs_chol": np.asarray(st.obs_chol, np.float64),
    }
    norm_t = {k: torch.tensor(v, dtype=torch.float32) for k, v in norm.items()}

    spec = dict(obs_dim=d_obs, act_dim=d_act, ensemble_size=cfg.ensemble_size, hidden_layers=cfg.hidden_layers,
                hidden_units=cfg.hidden_units, activation=cfg.activation, head=cfg.head, dt=float(cfg.dt),
                s_min=float(cfg.s_min), s_max=float(cfg.s_max))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = _build_model(spec)  # on the CPU: the same init on every device
    model.set_normalization(torch.cat([norm_t["obs_mean"], norm_t["act_mean"]]),
                            torch.cat([norm_t["obs_std"], norm_t["act_std"]]),
                            norm_t["delta_mean"], norm_t["delta_std"])
    model.to(device)
    if cuda_graph and device.type != "cuda":
        raise ValueError(f"--cuda-graph needs a CUDA device, not {device}")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, capturable=cuda_graph)
    gen = torch.Generator().manual_seed(cfg.seed + _RNG_OFFSET)
    history: list[dict] = []
    done, train_time = 0, 0.0

    if out.exists():
        ck = _read_checkpoint(out, device)
        old = dict(ck["train"])
        mine = cfg.resume_settings()
        diff = {k: (old.get(k), v) for k, v in mine.items() if old.get(k) != v}
        if diff:
            what = "; ".join(f"{k}: checkpoint {a!r}, this command {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"{out} was trained with other settings ({what}); use another --out or delete it")
        if ck["dataset"]["fingerprint"] != fingerprint:
            raise ValueError(f"{out} was trained on another dataset (fingerprint {ck['dataset']['fingerprint']}, "
                             f"this one {fingerprint}); use another --out or delete it")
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
        print(f"warpmb.train: resuming {out} at update {done} of {cfg.updates}", file=sys.stderr)

    obs_t = torch.tensor(eps.obs, dtype=torch.float32, device=device)
    act_t = torch.tensor(eps.actions, dtype=torch.float32, device=device)
    chol = norm_t["obs_chol"]  # noise is drawn on the CPU from ``gen`` (the same stream on every device)
    if cfg.model_type == "det":
        w = 1.0 / (norm["obs_std"] ** 2) if not cfg.standardize else 1.0 / (cfg.dt * norm["delta_std"]) ** 2
        state_weight = torch.tensor(w, dtype=torch.float32, device=device)
    else:
        state_weight = None
    e, b = cfg.ensemble_size, cfg.batch_size
    graphed = (GraphedUpdate(model, opt, obs_t, act_t, state_weight, e, b, cfg.input_noise > 0, cfg.nll_beta)
               if cuda_graph else None)
    end = cfg.updates if stop_after is None else min(cfg.updates, max(stop_after, done))

    def state(n_done: int) -> dict:
        return {
            "format": CHECKPOINT_FORMAT, "task": cfg.task, "dt": float(cfg.dt), "model": spec,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "normalization": norm_t, "train": cfg.to_dict(), "updates_done": n_done,
            "finished": n_done >= cfg.updates, "history": history, "optimizer": opt.state_dict(),
            "rng": gen.get_state(), "train_time_s": train_time,
            "dataset": {"path": dataset_path, "fingerprint": fingerprint, "base_dt": float(dataset.base_dt),
                        "levels": sorted(dataset.levels) if levels is None else levels,
                        "n_train_episodes": int(n_ep), "steps_per_episode": int(k_steps)},
            "versions": storage.versions(), "device": str(device), "device_name": device_name(device),
        }

    def save(n_done: int) -> None:
        storage.save_torch(out, state(n_done))
        storage.write_json(losses_path(out), {"task": cfg.task, "model_type": cfg.model_type,
                                              "updates_done": n_done, "loss": "mean over members",
                                              "history": history})
        _plot_losses(out, history)

    bar = tqdm(total=cfg.updates, initial=done, desc=f"train {cfg.task} {cfg.model_type}", unit="upd",
               disable=not progress, mininterval=1.0, file=sys.stderr)
    u = done
    while u < end:
        chunk_end = min(end, (u // cfg.log_every + 1) * cfg.log_every)
        t0 = time.perf_counter()
        losses, horizons = [], []
        for uu in range(u, chunk_end):
            h = horizon_at(uu, cfg.horizon, cfg.updates, cfg.schedule)
            ep, st_idx = sample_windows(n_ep, k_steps, h, e, b, gen)
            noise = sample_input_noise(chol, cfg.input_noise, (e, b), gen) if cfg.input_noise > 0 else None
            if graphed is not None:
                losses.append(graphed(h, ep, st_idx, noise))
            else:
                losses.append(gradient_update(model, opt, obs_t, act_t, ep.to(device), st_idx.to(device), h,
                                              state_weight=state_weight, nll_beta=cfg.nll_beta,
                                              noise=None if noise is None else noise.to(device)))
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
        return int(_read_checkpoint(out, "cpu")["updates_done"])
    except (FileNotFoundError, ValueError):
        return None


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
    fig.tight_layout()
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
    p.add_argument("--s-max", type=float, default=None, help="stoch: upper std bound (normalised units)")
    p.add_argument("--nll-beta", type=float, default=None,
                   help="stoch: beta of the beta-NLL in [0, 1] (default 0, the paper's NLL)")
    p.add_argument("--levels", type=_levels, default=None, help="dataset levels, e.g. 0,1,2 (default all)")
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
            nll_beta=args.nll_beta, levels=None if args.levels is None else tuple(args.levels), seed=args.seed,
            checkpoint_every=ckpt_every, log_every=log_every)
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
                     dataset_path=str(args.data), snapshot_every=args.snapshot_every, cuda_graph=args.cuda_graph)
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
