#!/usr/bin/env bash
# One device call that checks the GPU path and takes the kernels issue's numbers, after the two
# staging calls of ../shared/device/README.md. Run from the repo root on the GPU machine:
#   bash tools/gpu_session.sh            # writes $OUT/gpu_test.log, $OUT/bench/{bench.json,bench.md}
# Budget (H100, fresh machine): ~3 min mujoco-warp compile, ~1.5-2 min per fused rollout variant,
# then the timings. Keep it inside one 10-minute command: the task list is short on purpose.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
export WARP_CACHE_PATH=$HOME/warp-cache
timeout 240 python -m pytest tests/test_gpu.py -q -s -x 2>&1 | tee "$OUT/gpu_test.log" | grep -E "error per plan|passed|failed"
timeout 200 python -m warpmb.warmup --device cuda --tasks cartpole-swingup walker-walk --models det --no-true
timeout 300 python -m warpmb.bench --device cuda --tasks cartpole-swingup walker-walk --envs 1 16 64 \
  --impls learned/warp-graph learned/warp learned/torch-graph learned/torch-eager --out "$OUT/bench" 2>&1 | tail -30
