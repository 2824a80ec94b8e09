#!/usr/bin/env bash
# Here, without a GPU: collects the small-scale datasets of the study's tasks with C MuJoCo (the true
# model on this machine's cores) into DIR [.data]/<task>, for `carry` to the GPU machine, where
# tools/gpu_pipeline.sh keeps every level already there (saves the lease its collection, ~220 s).
# 2026-12-16 on this 2-core CPU: finger-spin 6 min, cartpole-swingup 21 min, walker-walk ~40 min.
# Resumable (finished levels and batches are kept). Environment: TASKS [finger-spin cartpole-swingup
# walker-walk], PER_LEVEL [20], MAX_STEPS [500] (gpu_pipeline.sh's defaults), ENVS [10] episodes side by
# side. Progress: DIR/collect.log, a line per level. Run from the repository root inside the venv:
#   setsid nohup nice -n 5 bash tools/collect_here.sh > /dev/null 2>&1 < /dev/null &
set -u
DIR=${1:-.data}
mkdir -p "$DIR"
for t in ${TASKS:-finger-spin cartpole-swingup walker-walk}; do
  for lv in 0 1 2 3 4; do
    python -m warpmb.collect --task "$t" --levels "$lv" --episodes "${PER_LEVEL:-20}" --envs "${ENVS:-10}" \
      --max-steps "${MAX_STEPS:-500}" --device cpu --backend mujoco-c --out "$DIR/$t" --no-progress \
      > "$DIR/collect-$t-$lv.log" 2>&1
    echo "$t level $lv rc $? $(date +%T)" >> "$DIR/collect.log"
  done
done
