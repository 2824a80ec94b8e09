#!/usr/bin/env bash
# Here, without a GPU: compile what the next lease launches (tools/aot_compile.py) into DIR [/tmp/aot] and
# pack it as .aot/aot.tar.xz for `carry` (tools/device_setup.sh unpacks it into the kernel cache there).
# Sets (SETS [study bench]): study = the det-vs-stoch study's rollouts (three tasks, both models, the
# evaluation's 2 and 5 environments) and mujoco-warp's modules of its tasks; bench = what
# `tools/gpu_bench_lease.sh one` times: walker and cartpole at B = 1, 16, 64, fp32 and TF32, NEW_TILINGS,
# and its A/Bs (cuBLASDx, two blocks per SM, 16 staging rows). The scalar-GEMM fp32 rollouts compile in
# seconds on the GPU machine too; the cuBLASDx ones (TF32, WARPMB_GEMM=mathdx) and mujoco-warp's are
# what the cache saves (2026-12-16 on this 2-core CPU: mujoco-warp's modules of three tasks 98 s, a
# cuBLASDx rollout 8-44 s, a scalar one 2-7 s). Run from the repository root inside the project's venv.
set -eu
DIR=${1:-/tmp/aot}
A="python tools/aot_compile.py --out $DIR"
TASKS=${TASKS:-cartpole-swingup finger-spin walker-walk}
BENCH_TASKS=${BENCH_TASKS:-walker-walk cartpole-swingup}
NEW_TILINGS=${NEW_TILINGS:-8,64,256 32,32,256}
for set in ${SETS:-study bench}; do
  case $set in
  study)
    $A --tasks $TASKS --models det stoch --envs 2 5 --true $TASKS ;;
  bench)
    $A --tasks $BENCH_TASKS --envs 1 16 64 --precisions fp32 tf32 --tilings $NEW_TILINGS
    WARPMB_GEMM=mathdx $A --tasks $BENCH_TASKS --models det stoch --envs 1 16 64 --tilings 16,32,256
    WARPMB_MIN_BLOCKS=2 $A --tasks $BENCH_TASKS --envs 1 16 64 --tilings 32,32,256
    WARPMB_STAGE_ROWS=16 $A --tasks $BENCH_TASKS --envs 1 16 64 --tilings 8,64,256 ;;
  *) echo "aot_sets.sh: unknown set $set (allowed: study bench)" >&2; exit 2 ;;
  esac
done
mkdir -p .aot
(cd "$DIR" && tar --exclude 'lto*' -cJf - $(ls -d */* | grep -v '/lto')) > .aot/aot.tar.xz
ls -la .aot/aot.tar.xz
