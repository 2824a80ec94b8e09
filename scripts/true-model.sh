#!/usr/bin/env bash
# Reproduces "True-model planner, 7 tasks, NVIDIA H200, 2026-12-13" (docs/results.md): the paper's MPC with the true
# model (mujoco-warp) on all seven tasks, 5 full episodes each (--seed 0, the 5 episodes batched in one
# planner), the seven tasks at once sharing the GPU. About 11 minutes on one H200 (161-644 s a task
# while sharing it), plus mujoco-warp's kernel compiles on a fresh machine (minutes).
#   bash scripts/true-model.sh OUT_DIR     # OUT_DIR/eval/<task>/summary.json, OUT_DIR/runs.md
set -euo pipefail
dir=${1:?usage: bash scripts/true-model.sh OUT_DIR}
tasks=(cartpole-swingup finger-spin ball_in_cup-catch walker-stand walker-walk walker-run humanoid-stand)

pids=()
for t in "${tasks[@]}"; do
  python -m warpmb.evaluate --task "$t" --model true --episodes 5 --envs 5 --seed 0 --device cuda \
    --out "$dir/eval/$t" --no-progress &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
python -m warpmb.diagnose summarize_runs "$dir" --out "$dir/runs.md"
