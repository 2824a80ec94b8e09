#!/usr/bin/env bash
# Starts, detached, the learning pipeline at the README's scale (tools/gpu_pipeline.sh) and, niced
# beside it, the compiles the closing benchmark needs (new tilings, torch.compile shapes); then
# waits up to WAIT seconds. Poll with `bash tools/gpu_wait.sh /tmp/runs S`; when the stage is done run
# tools/gpu_bench.sh. Run from the repo root on the GPU machine after the staging calls.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
RUNS=/tmp/runs
mkdir -p $RUNS /tmp/logs
export PER_LEVEL=${PER_LEVEL:-20} MAX_STEPS=${MAX_STEPS:-500} UPDATES=${UPDATES:-12000}
echo "start $(date +%s)" >> $RUNS/stage  # before the pollers below (tools/gpu_wait.sh: stages since the last start)
setsid nohup bash "$R/tools/gpu_pipeline.sh" $RUNS > $RUNS/pipeline.log 2>&1 < /dev/null &
sleep 20  # let the mujoco-warp compile start first: it is on the critical path
for t in ${BENCH_TASKS:-cartpole-swingup walker-walk}; do
  setsid nohup nice -n 10 python -m warpmb.warmup --device cuda --tasks "$t" --models det --no-true --envs 1 16 64 \
    > "/tmp/logs/warm-$t-auto.log" 2>&1 < /dev/null &
  for tl in ${NEW_TILINGS:-8,64,128 8,128,256 16,64,256}; do
    setsid nohup nice -n 10 python -m warpmb.warmup --device cuda --tasks "$t" --models det --no-true \
      --tiling "$tl" > "/tmp/logs/warm-$t-$tl.log" 2>&1 < /dev/null &
  done
done
setsid nohup nice -n 10 python -m warpmb.bench --device cuda --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} \
  --envs 1 16 64 --repeats 1 --impls learned/torch-compile --out /tmp/prebench > /tmp/logs/prebench.log 2>&1 < /dev/null &
# mujoco-warp against C MuJoCo on every task, once the pipeline's warm stage has filled the cache.
setsid nohup bash -c "bash '$R/tools/gpu_wait.sh' $RUNS 400 collect > /dev/null; timeout 400 python -m pytest \
  tests/test_gpu.py -q -s > /tmp/logs/gpu_test.log 2>&1" > /dev/null 2>&1 < /dev/null &
bash "$R/tools/gpu_wait.sh" $RUNS "${WAIT:-500}"
