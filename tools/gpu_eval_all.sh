#!/usr/bin/env bash
# Runs the README's true-model table on one GPU: every task, 5 seeds, full episodes, the paper's MPC
# settings, all tasks at once as separate processes sharing the GPU through CUDA MPS (each planning
# step is launch-latency bound, so concurrent processes overlap instead of queueing).
#   bash tools/gpu_eval_all.sh RUNS_DIR            # starts the jobs detached, returns at once
#   bash tools/gpu_eval_all.sh RUNS_DIR --wait S   # then waits up to S seconds for them
set -u
runs=${1:?usage: gpu_eval_all.sh RUNS_DIR [--wait SECONDS]}
mkdir -p "$runs"
if [ ! -e "$runs/.started" ]; then
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
  mkdir -p $CUDA_MPS_PIPE_DIRECTORY $CUDA_MPS_LOG_DIRECTORY
  nvidia-cuda-mps-control -d && echo "MPS daemon started" || echo "MPS not available: processes time-slice"
  for t in ball_in_cup-catch walker-walk walker-stand walker-run humanoid-stand cartpole-swingup finger-spin; do
    setsid nohup python -m warpmb.evaluate --task "$t" --episodes 5 --envs 5 --device cuda --seed 0 \
      --out "$runs/$t" --no-progress > "$runs/$t.log" 2>&1 < /dev/null &
  done
  touch "$runs/.started"
fi
if [ "${2:-}" = "--wait" ]; then
  end=$((SECONDS + ${3:-60}))
  while [ $SECONDS -lt $end ] && [ "$(ls "$runs"/*/summary.json 2>/dev/null | wc -l)" -lt 7 ]; do sleep 10; done
fi
for t in "$runs"/*.log; do echo "== $t"; tail -c 300 "$t"; echo; done
ls "$runs"/*/summary.json 2>/dev/null | wc -l
