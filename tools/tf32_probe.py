"""On the GPU: one TF32 fused rollout of a task's paper deterministic network (5 members, random weights
and inputs) per call, compared with the fp32 kernel on the same inputs. Prints one line:
``TASK TILING ok max_rel_diff`` (0 means TF32 was not honoured). Run one process per tiling: a crash
(an illegal memory access, as on the H100 on 2026-12-16 before each matmul site got its own GEMM) leaves
the process's CUDA context unusable.

    python tools/tf32_probe.py walker-walk 8,32,128 [--envs 1] [--particles 200] [--steps 10]
"""

from __future__ import annotations

import argparse
import math
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("task")
    p.add_argument("tiling", help="rows,chunk,block_dim")
    p.add_argument("--envs", type=int, default=1)
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--device", default="cuda", help="cuda, or cpu (a check of this script: TF32 is fp32 there)")
    args = p.parse_args(argv)
    import dataclasses

    import torch
    import warp as wp

    from warpmb.ensemble import paper_ensemble
    from warpmb.kernels import ensemble_mlp, rollout
    from warpmb.tasks import get_task

    task = get_task(args.task)
    model = paper_ensemble(args.task, args.device)  # seeds torch with 0: the inputs below follow from it
    params = ensemble_mlp.params_from_torch(model)
    b, n, t = args.envs, args.particles, args.steps
    start = torch.randn(b, task.obs_dim, device=args.device)
    actions = torch.rand(b, n, t, task.act_dim, device=args.device) * 2 - 1
    tiling = rollout.TileConfig.parse(args.tiling)
    obs = {}
    for precision in rollout.PRECISIONS:
        ws = rollout.allocate_rollout_workspace(params, b, n, t, "fixed", "tiled", dataclasses.replace(tiling, precision=precision))
        ret = torch.zeros((b, n), device=args.device)
        out = torch.zeros((model.ensemble_size, b * n, t, task.obs_dim), device=args.device)
        rollout.ensemble_rollout(params, task.name, wp.from_torch(start), wp.from_torch(actions), wp.from_torch(ret), ws,
                                 obs_out=wp.from_torch(out))
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        obs[precision] = out
    diff = float((obs["tf32"] - obs["fp32"]).abs().max() / obs["fp32"].abs().max().clamp_min(1e-30))
    ok = math.isfinite(diff) and bool(torch.isfinite(obs["fp32"]).all())
    print(f"{args.task} {tiling} {'ok' if ok else 'bad (non-finite)'} {diff:.3g}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
