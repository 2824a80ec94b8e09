"""Training checkpoints: where they and their side files live, reading them, and the model they hold.

A checkpoint (``warpmb.train`` writes it atomically with ``torch.save``) is a dict: ``format``
(CHECKPOINT_FORMAT), ``task``, ``dt``, ``model`` (the EnsembleMLP constructor arguments),
``state_dict``, ``normalization`` (obs/act/delta mean and std, obs_chol), ``train`` (the flat
``TrainConfig.to_dict``), ``updates_done``, ``finished``, ``history``, ``optimizer``, ``rng``,
``train_time_s`` (summed over the runs of a resumed training), ``train_time_runs_s`` (each run's share),
``dataset`` (path, fingerprint, base_dt, levels, n_train_episodes, steps_per_episode), ``versions``, ``device``, ``device_name``. A snapshot (``snapshot_path``) is the same
without ``optimizer`` and ``rng``, with ``snapshot: True``. Side files: ``CKPT.losses.json`` (the loss
history) and ``CKPT.losses.png``.

Reading needs torch and the model class only, not the trainer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .ensemble import EnsembleMLP

CHECKPOINT_FORMAT = "warpmb.train/1"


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


def read_checkpoint(path: Path | str, device: torch.device | str = "cpu") -> dict:
    """The whole checkpoint dict as train wrote it (optimizer and random state included), format checked.

    Raises:
      FileNotFoundError: no file; ValueError: not a (complete) warpmb checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which and why
        first = next((line for line in str(e).splitlines() if line.strip()), "")  # (torch's run over many lines)
        raise ValueError(f"{path} is not a readable warpmb checkpoint ({type(e).__name__}: {first})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a warpmb training checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    return ck


def build_model(spec: dict) -> EnsembleMLP:
    """An EnsembleMLP from a checkpoint's ``model`` entry (its constructor arguments; without a std_param,
    as every checkpoint written before it existed, the Gaussian head bounds the std), untrained."""
    return EnsembleMLP(spec["obs_dim"], spec["act_dim"], ensemble_size=spec["ensemble_size"],
                       hidden_layers=spec["hidden_layers"], hidden_units=spec["hidden_units"],
                       activation=spec["activation"], head=spec["head"], dt=spec["dt"],
                       s_min=spec["s_min"], s_max=spec["s_max"], std_param=spec.get("std_param", "std"))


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
    ck = read_checkpoint(path, device)
    model = build_model(ck["model"]).to(device)
    model.load_state_dict(ck["state_dict"])
    info = {k: v for k, v in ck.items() if k not in ("state_dict", "optimizer", "rng", "format")}
    info["normalization"] = {k: v.cpu().numpy() for k, v in ck["normalization"].items()}
    info["obs_var"] = info["normalization"]["obs_std"].astype(np.float64) ** 2
    return model, info
