#!/usr/bin/env bash
# Issue 3 alone in a short lease (no study before it): compile every kernel the closing benchmark
# times, one process per (task, tiling) so the compiles run in parallel, then tools/gpu_bench.sh's fp32
# sweep (BENCH_TF32=0; run it again with BENCH_TF32=1 TILINGS=auto or tools/gpu_ncu.sh in the next call).
# From the repo root on the GPU machine after staging. BENCH_TASKS [cartpole-swingup walker-walk],
# NEW_TILINGS [8,64,128 8,128,256 16,64,256], WARM_TIMEOUT [240] seconds.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
mkdir -p /tmp/benchwarm
t0=$(date +%s)
for t in ${BENCH_TASKS:-cartpole-swingup walker-walk}; do
  for tl in auto ${NEW_TILINGS:-8,64,128 8,128,256 16,64,256}; do
    timeout ${WARM_TIMEOUT:-240} python -m warpmb.warmup --device cuda --tasks $t --models det --no-true --envs 1 16 64 \
      --tiling $tl > /tmp/benchwarm/$t-$tl.log 2>&1 &
  done
  timeout ${WARM_TIMEOUT:-240} python -m warpmb.warmup --device cuda --tasks $t --models det --no-true --envs 1 16 64 \
    --precision tf32 > /tmp/benchwarm/$t-tf32.log 2>&1 &
done
for pr in fp32 tf32; do  # torch.compile's shapes into inductor's disk cache
  timeout ${WARM_TIMEOUT:-240} python -m warpmb.bench --device cuda --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} \
    --envs 1 16 64 --repeats 1 --impls learned/torch-compile --precision $pr --out /tmp/prebench-$pr \
    > /tmp/benchwarm/torch-compile-$pr.log 2>&1 &
done
wait
echo "warm-ups done in $(( $(date +%s) - t0 )) s"; tail -n 2 /tmp/benchwarm/*.log | cut -c1-200
mkdir -p /tmp/study/logs; cp /tmp/benchwarm/*.log /tmp/study/logs/ 2>/dev/null
cd "$R" && RUNS=/tmp/study BENCH_TF32=${BENCH_TF32:-0} bash tools/gpu_bench.sh
