#!/usr/bin/env bash
# Nsight Compute profile of the fused Warp rollout (issue 3: what bounds it): walker-walk's paper
# network at B = 1 (latency) and B = 64 (throughput), one rollout launch each, with the sections that
# say whether it is latency, memory or compute bound (speed of light, occupancy, warp stall reasons,
# memory workload, scheduler). On a quiet GPU, from the repo root on the GPU machine after staging;
# writes $OUT/ncu_walker_b<B>.txt.   ENVS [1 64], NCU_TIMEOUT [200] seconds per profile.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu 2>/dev/null | head -1)
[ -n "$NCU" ] || { echo "no ncu on this machine"; exit 1; }
for b in ${ENVS:-1 64}; do
  timeout ${NCU_TIMEOUT:-200} "$NCU" --target-processes all --kernel-name regex:rollout --launch-skip 2 --launch-count 1 \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section MemoryWorkloadAnalysis --section SchedulerStats \
    python -m warpmb.bench --device cuda --tasks walker-walk --envs "$b" --impls learned/warp --repeats 3 \
    --tiling auto --out "/tmp/ncu-bench-$b" > "$OUT/ncu_walker_b$b.txt" 2>&1
  echo "== B=$b: rc $?"; grep -E "Duration|Compute \(SM\) Throughput|Memory Throughput|Achieved Occupancy|Stall|Registers Per|Shared Memory Config|Block Size|Grid Size" "$OUT/ncu_walker_b$b.txt" | head -30
done
