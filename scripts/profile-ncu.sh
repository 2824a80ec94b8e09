#!/usr/bin/env bash
# Reproduces the Nsight Compute profile of the fused Warp rollout (docs/performance.md, "What bounds the
# fused rollout (NVIDIA H200, 2026-12-16)"): walker-walk's paper network at B = 1
# (latency) and B = 64 (throughput), one rollout launch each, with the sections that tell latency,
# memory and compute bounds apart; the published profile's build: the cuBLASDx GEMM (WARPMB_GEMM=mathdx,
# fp32's default GEMM is now the scalar one) at tiling 8x32x128 (B = 1) and 64x32x256 (B = 64). Needs Nsight Compute's `ncu` on PATH and a quiet GPU. About 3
# minutes on one H100 or H200 once the rollout is compiled.
# With GEMM "register" it profiles the register GEMM at auto's H200 tilings instead (8x32x256-register at B = 1,
# 64x32x256-register at B = 64; not run yet).
#   bash scripts/profile-ncu.sh OUT_DIR [mathdx|register]   # OUT_DIR/ncu_walker_b1.txt, OUT_DIR/ncu_walker_b64.txt
set -euo pipefail
usage="usage: bash scripts/profile-ncu.sh OUT_DIR [mathdx|register]"
dir=${1:?$usage}
gemm=${2:-mathdx}
case $gemm in mathdx|register) ;; *) echo "$usage" >&2; echo "GEMM $gemm is not known; allowed: mathdx, register" >&2; exit 2 ;; esac
mkdir -p "$dir"

for b in 1 64; do
  if [ "$gemm" = register ]; then
    tiling=8,32,256,register; [ "$b" = 64 ] && tiling=64,32,256,register
  else
    tiling=8,32,128; [ "$b" = 64 ] && tiling=64,32,256
  fi
  WARPMB_GEMM=$gemm ncu --target-processes all --kernel-name regex:rollout --launch-skip 2 --launch-count 1 \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section MemoryWorkloadAnalysis --section SchedulerStats \
    python -m warpmb.bench --device cuda --tasks walker-walk --envs "$b" --impls learned/warp --repeats 3 \
      --tiling "$tiling" --out "$dir/bench_b$b" > "$dir/ncu_walker_b$b.txt"
done
