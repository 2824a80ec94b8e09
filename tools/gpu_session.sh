#!/usr/bin/env bash
# One device call for the kernels issue, after the two staging calls of ../shared/device/README.md:
# compiles the fused rollout in several tilings (in parallel, on the CPU) while a tiny
# collect -> train -> evaluate pipeline checks the CUDA path end to end, then times the learned-model
# planning step on a quiet GPU. Run from the repo root on the GPU machine:
#   bash tools/gpu_session.sh       # $OUT/session.log, $OUT/bench/{bench.json,bench.md}, $OUT/smoke.md
# TILINGS (rows,chunk,block_dim list) and BENCH_TASKS may be overridden.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
TILINGS=${TILINGS:-16,16,128 8,32,128 16,32,128 32,32,256 64,32,256}
BENCH_TASKS=${BENCH_TASKS:-cartpole-swingup walker-walk}
log=$OUT/session.log
nvidia-smi -L | tee -a "$log"
mkdir -p /tmp/logs
t0=$SECONDS
for t in $BENCH_TASKS; do
  for tl in $TILINGS; do
    timeout 330 python -m warpmb.warmup --device cuda --tasks "$t" --models det --no-true --tiling "$tl" \
      > "/tmp/logs/warm-$t-$tl.log" 2>&1 &
  done
done
TASKS="cartpole-swingup walker-walk" PER_LEVEL=2 MAX_STEPS=60 UPDATES=300 EVAL_EPISODES=2 EVAL_STEPS=30 \
  COLLECT_BACKEND=mujoco-c timeout 330 bash "$R/tools/gpu_pipeline.sh" /tmp/smoke > /tmp/logs/smoke.log 2>&1 &
wait
echo "compile + smoke phase: $((SECONDS - t0)) s" | tee -a "$log"
cat /tmp/logs/warm-*.log /tmp/logs/smoke.log >> "$log"
for f in /tmp/smoke/logs/*.log; do echo "== $f"; tail -c 600 "$f"; done >> "$log"
python "$R/tools/summarize_runs.py" /tmp/smoke --out "$OUT/smoke.md" >/dev/null 2>>"$log"
echo quit | nvidia-cuda-mps-control 2>/dev/null; sleep 1
timeout 220 python -m warpmb.bench --device cuda --tasks $BENCH_TASKS --envs 1 16 64 --tiling $TILINGS \
  --impls learned/warp-graph learned/torch-graph learned/torch-eager learned/warp --out "$OUT/bench" 2>&1 \
  | grep -v "^bench:" | tail -80 | tee -a "$log"
echo "total: $((SECONDS - t0)) s" | tee -a "$log"
