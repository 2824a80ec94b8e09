"""Per-dimension one-step fit of trained ensembles on their dataset's test split.

    python -m warpmb.diagnose head_probe --data DATASET CKPT [CKPT ...]

For each checkpoint: the mean absolute error of the predicted derivative (x' - x) / dt, and for a
Gaussian head its predicted std and the fraction of predictions within 10% of the largest std the
head can give (warpmb.ensemble.std_supremum: s_min + softplus(s_max - s_min), or s_min + s_max for a
log-std head), all in the model's output-normalised units (divided by out_std), averaged over members
and the test split's transitions. A Gaussian head whose std sits at that bound on some dimensions while
its mean there fits worse than a deterministic model's has explained those dimensions as noise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ..data import Dataset, subsample
from ..ensemble import EnsembleMLP, std_supremum
from ..train import load_checkpoint
from . import prog


def probe(model: EnsembleMLP, dataset: Dataset) -> dict[str, np.ndarray]:
    """{'abs_err': (obs_dim,), and for a Gaussian head 'std': (obs_dim,), 'at_bound': (obs_dim,)}."""
    ep = subsample(dataset.split("test"), dataset.base_dt, model.dt)
    d = ep.obs.shape[-1]
    obs = torch.as_tensor(ep.obs[:, :-1].reshape(-1, d), dtype=torch.float32)
    nxt = torch.as_tensor(ep.obs[:, 1:].reshape(-1, d), dtype=torch.float32)
    act = torch.as_tensor(ep.actions.reshape(-1, ep.actions.shape[-1]), dtype=torch.float32)
    e = model.ensemble_size
    with torch.no_grad():
        mean, std = model(obs.expand(e, -1, -1), act.expand(e, -1, -1))
    target = (nxt - obs) / model.dt
    out = {"abs_err": ((mean - target) / model.out_std).abs().mean((0, 1)).numpy()}
    if std is not None:
        s = std / model.out_std
        out["std"] = s.mean((0, 1)).numpy()
        bound = std_supremum(model.s_min, model.s_max, model.std_param)
        out["at_bound"] = (s > 0.9 * bound).float().mean((0, 1)).numpy()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog("head_probe"), description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the dataset folder the models were trained on")
    ap.add_argument("ckpts", type=Path, nargs="+")
    args = ap.parse_args(argv)
    from ..storage import read_input
    try:
        dataset = read_input(args.data, Dataset.load, "--data")
        loaded = [(ckpt, *read_input(ckpt, load_checkpoint, "checkpoint")) for ckpt in args.ckpts]
    except ValueError as e:
        ap.error(str(e))
    np.set_printoptions(precision=3, suppress=True, linewidth=200)
    for ckpt, model, info in loaded:
        print(f"{ckpt}: {model.head}, {info['updates_done']} updates, dt {model.dt}")
        for name, v in probe(model, dataset).items():
            print(f"  {name:9s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
