#!/usr/bin/env bash
# The learning agent as the data source (docs/results.md, "Datasets from a learning agent"): the
# data-source ablation's learner settings at the small scale (five learner rounds of 20 episodes of
# 500 steps: round 0 smooth random actions, rounds 1-4 the CEM agent planning on an ensemble trained on
# the rounds before), the paper's det and stoch ensembles trained on that dataset (3 seeds, 12k updates)
# and planned on 2 full episodes each; then each det model once more with the first 3 s planned by the
# true model (--true-prefix 300: getting up separated from walking), on seed 0's start states.
#
#   bash scripts/learner-study.sh OUT_DIR [TASK ...]      # default: walker-walk
#
# Needs one CUDA GPU. The learned models plan with the torch CUDA-graph planner (--learned-backend
# torch-graph; the faster one for walker at the rounds' 20 environments, docs/performance.md). Every
# command resumes where it stopped when run again.
set -euo pipefail
store=${1:?usage: bash scripts/learner-study.sh OUT_DIR [TASK ...]}
shift
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(walker-walk)
python -m warpmb.ablate data-source --tasks "${tasks[@]}" --seeds 3 --scale small --settings "det learner" \
  "stoch learner" --device cuda --workers 6 --train-cuda-graph --learned-backend torch-graph --no-progress \
  --out "$store"
for task in "${tasks[@]}"; do
  i=0
  for ckpt in "$store"/models/"$task"-det-*/model.pt.u00012000.pt; do
    python -m warpmb.evaluate --task "$task" --model "$ckpt" --episodes 2 --backend torch-graph \
      --true-prefix 300 --true-backend mujoco-c --out "$store/true-prefix/$task-det-$i" --no-progress &
    i=$((i + 1))
  done
  wait
done
python -m warpmb.report "$store"
