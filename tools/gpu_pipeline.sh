#!/usr/bin/env bash
# The learning half on one GPU: collect every task's five levels, train the paper's deterministic and
# stochastic ensembles, plan with each checkpoint through the Warp kernels. Every (task, level),
# every training and every evaluation is its own process; they share the GPU through CUDA MPS (each
# is latency bound, so they overlap instead of queueing). Each stage is resumable (the commands are).
#   bash tools/gpu_pipeline.sh RUNS_DIR                 # after `source tools/device_setup.sh && cd /tmp/pkg`
# Scale (environment variables, defaults in brackets): TASKS [cartpole-swingup finger-spin
# ball_in_cup-catch walker-walk], PER_LEVEL episodes per level [20], MAX_STEPS control steps per
# collected episode [500], UPDATES [12000], MODELS [det stoch], DET_SEEDS / STOCH_SEEDS training seeds
# [0 1 2 / 0], EVAL_EPISODES [5], EVAL_CONCURRENCY [4], EVAL_STEPS
# [full episode], BACKEND of the learned planner [warp-graph], COLLECT_BACKEND [mujoco-warp], DEVICE [cuda],
# STAGES [collect train evaluate] (a subset runs only those; "collect" includes the compile stage and
# keeps every RUNS_DIR/data/TASK/level_K.npz already there, whatever it was collected with),
# TRAIN_FLAGS [--cuda-graph on CUDA; a failed graphed run is resumed eagerly], WARM_ENVS batch sizes whose
# tilings the compile stage builds [5].
# Progress: RUNS_DIR/stage (start | warm | collect | train | evaluate | done) and RUNS_DIR/logs/*.log.
set -u
runs=${1:?usage: gpu_pipeline.sh RUNS_DIR}
TASKS=${TASKS:-cartpole-swingup finger-spin ball_in_cup-catch walker-walk}
PER_LEVEL=${PER_LEVEL:-20}
MAX_STEPS=${MAX_STEPS:-500}
UPDATES=${UPDATES:-12000}
MODELS=${MODELS:-det stoch}
DET_SEEDS=${DET_SEEDS:-0 1 2}
STOCH_SEEDS=${STOCH_SEEDS:-0}
EVAL_EPISODES=${EVAL_EPISODES:-5}
EVAL_CONCURRENCY=${EVAL_CONCURRENCY:-4}
DEVICE=${DEVICE:-cuda}
BACKEND=${BACKEND:-warp-graph}
COLLECT_BACKEND=${COLLECT_BACKEND:-mujoco-warp}
STAGES=${STAGES:-collect train evaluate}
TRAIN_FLAGS=${TRAIN_FLAGS---cuda-graph}
[ "$DEVICE" = cpu ] && TRAIN_FLAGS=""
steps_arg=${EVAL_STEPS:+--max-steps $EVAL_STEPS}
mkdir -p "$runs/logs" "$runs/data" "$runs/models" "$runs/eval"
export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
mkdir -p $CUDA_MPS_PIPE_DIRECTORY $CUDA_MPS_LOG_DIRECTORY
pgrep -f nvidia-cuda-mps-control >/dev/null || nvidia-cuda-mps-control -d || echo "no MPS: processes time-slice"

stage() { echo "$1 $(date +%s)" >> "$runs/stage"; echo "== $1 $(date)"; }
pids=(); logs=()
bg() {  # bg LOG CMD...: runs CMD in the background with its output in LOG, for run_all
  local log=$1; shift
  "$@" > "$log" 2>&1 &
  pids+=($!); logs+=("$log")
}
run_all() {  # waits for the bg jobs (and any other); one line per job that exited non-zero
  local i
  for i in "${!pids[@]}"; do
    wait "${pids[$i]}" || echo "FAILED: ${logs[$i]}: $(grep -E 'Error' "${logs[$i]}" | tail -1)"
  done
  wait
  pids=(); logs=()
}
train_one() {  # CUDA-graph updates first; should they fail, the eager loop resumes from the last checkpoint
  python -m warpmb.train "$@" $TRAIN_FLAGS && return 0
  [ -n "$TRAIN_FLAGS" ] || return 1
  echo "warpmb pipeline: retrying without $TRAIN_FLAGS"
  python -m warpmb.train "$@"
}
want() { case " $STAGES " in *" $1 "*) return 0;; *) return 1;; esac; }
stage start  # tools/gpu_wait.sh reads the stages after the last start (a RUNS_DIR used before keeps its lines)

if want collect; then
stage warm  # mujoco-warp's kernels are compiled into the cache first; the collectors then load them
have() { [ -e "$runs/data/$1/level_$2.npz" ]; }  # a level already there (e.g. carried along) is kept as it is
missing_true=()  # tasks with a level to collect by planning with the true model
for t in $TASKS; do
  for lv in 1 2 3 4; do have "$t" "$lv" || { missing_true+=("$t"); break; }; done
done
for t in $TASKS; do  # random actions need no GPU: start them now
  have "$t" 0 && continue
  bg "$runs/logs/collect-$t-0.log" python -m warpmb.collect --task "$t" --levels 0 --episodes "$PER_LEVEL" \
    --max-steps "$MAX_STEPS" --device "$DEVICE" --out "$runs/data/$t" --no-progress
done
# The fused rollouts of every network the later stages use compile on the CPU meanwhile.
for t in $TASKS; do
  python -m warpmb.warmup --device "$DEVICE" --tasks "$t" --models $MODELS --no-true --envs ${WARM_ENVS:-5} \
    > "$runs/logs/warmup-$t.log" 2>&1 &
done
if [ "$COLLECT_BACKEND" = mujoco-warp ]; then  # one process per task: part of the kernels is per model
  warm=()  # (H100, 2026-12-13, one process for all four: cartpole 73 s, finger 102 s, ball 15 s, walker 18 s)
  for t in "${missing_true[@]}"; do
    python -m warpmb.warmup --device "$DEVICE" --tasks "$t" --models > "$runs/logs/warmup-true-$t.log" 2>&1 &
    warm+=($!)
  done
  [ ${#warm[@]} -gt 0 ] && wait "${warm[@]}"
fi

stage collect
for t in $TASKS; do
  for lv in 1 2 3 4; do
    have "$t" "$lv" && { echo "kept $runs/data/$t/level_$lv.npz"; continue; }
    bg "$runs/logs/collect-$t-$lv.log" python -m warpmb.collect --task "$t" --levels "$lv" --episodes "$PER_LEVEL" \
      --max-steps "$MAX_STEPS" --device "$DEVICE" --backend "$COLLECT_BACKEND" --out "$runs/data/$t" --no-progress
  done
done
run_all
fi

seeds_of() { if [ "$1" = det ]; then echo "$DET_SEEDS"; else echo "$STOCH_SEEDS"; fi; }

if want train; then
stage train
for t in $TASKS; do
  for m in $MODELS; do
    for s in $(seeds_of "$m"); do
      bg "$runs/logs/train-$t-$m-s$s.log" train_one --task "$t" --data "$runs/data/$t" --model "$m" \
        --updates "$UPDATES" --seed "$s" --device "$DEVICE" --out "$runs/models/$t-$m-s$s.pt" --no-progress
    done
  done
done
run_all
fi

if want evaluate; then
stage evaluate
# Planning with the big networks is GPU-throughput bound (finger's 4x512 x 500 particles: ~0.5 TFLOP per
# planning step of 5 envs), so the evaluations share the GPU with at most EVAL_CONCURRENCY processes, in
# the order of MODELS, seeds, TASKS: the first seed of every task's first model finishes first.
for m in $MODELS; do
  for s in $(seeds_of "$m"); do
    for t in $TASKS; do
      [ -e "$runs/models/$t-$m-s$s.pt" ] || continue
      while [ "$(jobs -rp | wc -l)" -ge "$EVAL_CONCURRENCY" ]; do sleep 2; done
      bg "$runs/logs/eval-$t-$m-s$s.log" python -m warpmb.evaluate --task "$t" --model "$runs/models/$t-$m-s$s.pt" \
        --backend "$BACKEND" --data "$runs/data/$t" --episodes "$EVAL_EPISODES" $steps_arg --device "$DEVICE" \
        --seed 0 --out "$runs/eval/$t-$m-s$s" --no-progress
    done
  done
done
run_all
fi
stage "${DONE_STAGE:-done}"
