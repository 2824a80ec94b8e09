"""Compiles the fused rollouts a GPU run will launch, here on a machine without a GPU, into a Warp
kernel cache that travels to the GPU machine (carry it, then point WARP_CACHE_PATH at it).

Warp compiles CUDA code with NVRTC, which needs no GPU; a module's cache entry is named by its content
hash and block_dim, so the GPU machine loads the cubin instead of compiling it (minutes there per
variant, ~6 s here once cuBLASDx's LTO files exist). Needs WARPMB_CUDA_OUTPUT=cubin (the default) on
the GPU machine, whose architecture is --arch.

    python tools/aot_rollouts.py --tasks walker-walk cartpole-swingup --tilings 8,32,128 64,32,256 \
        --precisions fp32 tf32 --arch 90 --out .aot
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--models", nargs="+", default=["det"], choices=["det", "stoch"])
    p.add_argument("--tilings", nargs="+", required=True, help="rows,chunk,block_dim (as auto_tiling picks on the GPU)")
    p.add_argument("--precisions", nargs="+", default=["fp32"], choices=["fp32", "tf32"])
    p.add_argument("--arch", type=int, default=90, help="the GPU's compute capability (H100, H200: 90)")
    p.add_argument("--out", required=True, help="the cache folder (WARP_CACHE_PATH on the GPU machine)")
    args = p.parse_args(argv)
    os.environ["WARP_CACHE_PATH"] = args.out
    import warp as wp
    wp.config.kernel_cache_dir = args.out
    from warpmb.config import paper_model
    from warpmb.kernels import rollout
    from warpmb.kernels.rewards import task_reward_func
    from warpmb.tasks import get_task

    for name in args.tasks:
        task = get_task(name)
        reward_fn, _ = task_reward_func(name)
        for kind in args.models:
            m = paper_model(task.domain, kind)
            for text in args.tilings:
                for precision in args.precisions:
                    tl = rollout.TileConfig.parse(text)
                    kernel = rollout._fused_kernel(reward_fn, task.obs_dim, task.act_dim, m.hidden_units, m.hidden_layers,
                                                   kind == "stoch", tl.rows, tl.chunk, precision)
                    kernel.module.options["block_dim"] = tl.block_dim  # the launch's block_dim names the entry
                    t0 = time.time()
                    paths = wp.compile_aot_module(kernel.module, arch=args.arch, use_ptx=False)
                    print(f"{name} {kind} {text} {precision}: {time.time() - t0:.1f} s -> {paths[-1]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
