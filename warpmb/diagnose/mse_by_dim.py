"""The 0.5 s multi-step MSE of checkpoints split by observation dimension and field.

    python -m warpmb.diagnose mse_by_dim CHECKPOINT [CHECKPOINT ...] --data DATASET_DIR [--stride 10]

Prints, per checkpoint, the MSE of warpmb.metrics (mean rollout of every member from every
stride-th start of the test split, normalised by the training data's variance) and its per-dimension
parts (``MultiStepMSE.per_dim``), grouped by the task's observation fields. Evaluations record the same
split as ``mse_per_dim`` (stride 1); this reads it off checkpoints whose records predate that.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import prog


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog("mse_by_dim"), description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--data", type=Path, required=True, help="the dataset the checkpoints were trained on")
    p.add_argument("--stride", type=int, default=10, help="every N-th start of every test episode (default 10)")
    args = p.parse_args(argv)
    from ..data import Dataset
    from ..metrics import multistep_mse_detail
    from ..tasks import get_task
    from ..train import load_checkpoint

    from ..storage import read_input

    for ckpt in args.checkpoints:
        try:
            model, info = read_input(ckpt, load_checkpoint, "checkpoint")
            ds = read_input(args.data, lambda d: Dataset.load(d, task=info["task"]), "--data")
        except ValueError as e:
            p.error(str(e))
        r = multistep_mse_detail(model, ds.split("test"), ds.base_dt, 0.5, info["obs_var"], stride=args.stride)
        task = get_task(info["task"])
        fields = [f"{name} " + " ".join(f"{v:.3g}" for v in r.per_dim[task.obs_slice(name)])
                  for name, _ in task.obs_fields]
        print(f"{ckpt}: {info['task']}, MSE {r.mse:.4g} over {r.n_starts} starts; "
              + "; ".join(fields))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
