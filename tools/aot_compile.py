"""Compiles the Warp kernels a GPU run will launch, here on a machine without a GPU, into a Warp kernel
cache that travels to the GPU machine: the fused rollouts of the learned models, and (``--true``) every
module a mujoco-warp rollout of the task loads, found by running one on Warp's CPU device.

Warp compiles CUDA code with NVRTC, which needs no GPU, and names a module's cache entry by its
content hash and block_dim, so the GPU machine loads these cubins instead of compiling them (1.5-2
minutes per variant there; 5-80 s here). The tilings are those ``auto`` picks on the target GPU for
``--envs`` environments of the task's paper particles (``--sms``, ``--shared-bytes``: an H100 or H200
by default), or ``--tilings`` given. The GPU machine must compile to cubin (WARPMB_CUDA_OUTPUT=cubin,
the default; ``--ptx-arch 75`` also writes the PTX that Warp's own choice loads there). mujoco-warp's
modules are compiled at their default block_dim, which is what its launches without an explicit one use
on the GPU; kernels that only a CUDA run takes, or that it launches with another block_dim, still
compile there.

    python tools/aot_compile.py --tasks walker-walk cartpole-swingup --envs 1 16 64 --precisions fp32 tf32 \\
        --out /tmp/aot && mkdir -p .aot && tar -C /tmp/aot --exclude lto -cJf .aot/aot.tar.xz .
    # on the GPU machine: mkdir -p $WARP_CACHE_PATH && tar -C $WARP_CACHE_PATH -xJf .aot/aot.tar.xz
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

H100_SMS = 132
H100_SHARED_BYTES = 232_448
"""An H100's (and H200's) SM count and opt-in shared memory per block (227 KiB)."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="*", default=[], help="learned-model rollouts of these tasks")
    p.add_argument("--true", nargs="*", default=[], metavar="TASK", help="mujoco-warp's modules for these tasks")
    p.add_argument("--models", nargs="+", default=["det"], choices=["det", "stoch"])
    p.add_argument("--envs", nargs="+", type=int, default=[1], help="environments per planning step (auto's tilings)")
    p.add_argument("--tilings", nargs="*", default=[], help="rows,chunk,block_dim beside auto's")
    p.add_argument("--precisions", nargs="+", default=["fp32"], choices=["fp32", "tf32"])
    p.add_argument("--arch", type=int, default=90, help="the GPU's compute capability (H100, H200: 90)")
    p.add_argument("--sms", type=int, default=H100_SMS)
    p.add_argument("--shared-bytes", type=int, default=H100_SHARED_BYTES)
    p.add_argument("--ptx-arch", type=int, default=None, help="also PTX for this arch (75: Warp's own choice on new drivers)")
    p.add_argument("--out", required=True, help="the cache folder (WARP_CACHE_PATH on the GPU machine)")
    args = p.parse_args(argv)
    import warp as wp
    wp.config.kernel_cache_dir = args.out  # before the kernels' wp.init()
    from warpmb.config import paper_planner
    from warpmb.ensemble import paper_ensemble
    from warpmb.kernels import ensemble_mlp, rollout
    from warpmb.tasks import get_task

    for name in args.tasks:
        task = get_task(name)
        particles = paper_planner(task.domain).n_particles
        for kind in args.models:
            model = paper_ensemble(name, kind=kind, seed=None)
            params = ensemble_mlp.params_from_torch(model)
            tilings = [rollout.pick_tiling(params, b * particles, args.sms, args.shared_bytes) for b in args.envs]
            tilings += [rollout.TileConfig.parse(t) for t in args.tilings]
            for tl in tilings:  # a tiling that cannot launch there is refused here, not on the lease
                rollout.check_rollout_tiled(params, tl, args.shared_bytes)
            for tl in dict.fromkeys(tilings):
                for precision in args.precisions:
                    tiling = dataclasses.replace(tl, precision=precision)
                    t0 = time.time()
                    paths = rollout.compile_rollout_aot(params, name, tiling, args.arch)
                    if args.ptx_arch:
                        paths += rollout.compile_rollout_aot(params, name, tiling, args.ptx_arch, use_ptx=True)
                    print(f"{name} {kind} {tiling}: {time.time() - t0:.1f} s -> {paths[0].parent.name}", file=sys.stderr)
    if args.true:
        import torch
        from warp._src import context

        from warpmb.warmup import warm_up_true
        for name in args.true:
            t0 = time.time()
            warm_up_true(name, torch.device("cpu"))
            print(f"{name}: mujoco-warp on the CPU in {time.time() - t0:.1f} s", file=sys.stderr)
        mods = [m for m in context.user_modules.values() if m.execs]  # loaded by the CPU runs above
        t0 = time.time()
        for m in mods:
            wp.compile_aot_module(m, arch=args.arch, use_ptx=False)
        print(f"{len(mods)} modules for sm_{args.arch} in {time.time() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
