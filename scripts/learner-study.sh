#!/usr/bin/env bash
# The learning agent as the data source (docs/results.md, "Datasets from a learning agent"): the
# data-source ablation's learner settings (five learner rounds: round 0 smooth random actions, rounds
# 1-4 the CEM agent planning on an ensemble trained on the rounds before), the paper's det and stoch
# ensembles trained on that dataset (3 seeds) and planned on 2 full episodes per snapshot; then each
# walker or humanoid det model once more with the first 3 s planned by the true model (--true-prefix
# 300: getting up separated from walking), on seed 0's start states.
#
#   bash scripts/learner-study.sh OUT_DIR [--scale small|medium] [--learner-precision P] [TASK ...]
#                                                   # default: small, fp32, walker-walk
#
# small: 5 rounds x 20 episodes of 500 steps, 12k updates; medium: 5 rounds x 100 episodes of 500
# steps (the paper's 500 episodes per task, 5 s each), 20k updates. Needs one CUDA GPU. The learned
# models plan with the torch CUDA-graph planner (--learned-backend torch-graph; the faster one for
# walker at B >= 16, docs/performance.md). --learner-precision tf32 (or fp16, bf16) lets the rounds'
# agent plan on the tensor cores (finger-spin's 4 x 512 network, 500 particles: the rounds' planning is
# most of the dataset's time); the final models are evaluated in fp32 either way. Every command
# resumes where it stopped when run again.
set -euo pipefail
usage="usage: bash scripts/learner-study.sh OUT_DIR [--scale small|medium] [--learner-precision P] [TASK ...]"
store=${1:?$usage}
shift
scale=small
precision=fp32
while [ $# -gt 0 ]; do
  case $1 in
    --scale) scale=${2:?--scale needs a name}; shift 2 ;;
    --learner-precision) precision=${2:?--learner-precision needs one of fp32 tf32 fp16 bf16}; shift 2 ;;
    --*) echo "$usage" >&2; echo "unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(walker-walk)
updates=$(python -c "from warpmb.experiments import get_scale; print(get_scale('$scale').updates)")
python -m warpmb.ablate data-source --tasks "${tasks[@]}" --seeds 3 --scale "$scale" --settings "det learner" \
  "stoch learner" --device cuda --workers $((6 * ${#tasks[@]})) --train-cuda-graph --learned-backend torch-graph \
  --learner-precision "$precision" --no-progress --out "$store"
for task in "${tasks[@]}"; do
  case $task in walker-* | humanoid-*) ;; *) continue ;; esac
  i=0
  for ckpt in "$store"/models/"$task"-det-*/model.pt.u$(printf %08d "$updates").pt; do
    python -m warpmb.evaluate --task "$task" --model "$ckpt" --episodes 2 --backend torch-graph \
      --true-prefix 300 --true-backend mujoco-c --out "$store/true-prefix/$task-det-$i" --no-progress
    i=$((i + 1))
  done
done
python -m warpmb.report "$store"
