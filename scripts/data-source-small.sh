#!/usr/bin/env bash
# The data-source ablation at the small scale (docs/results.md, "The data-source ablation at the small
# scale"): per task, equal transitions (5 levels x 20 episodes of 500 steps) from the true model's MPC
# agent (mpc), the learning agent's rounds (learner) and the mpc levels as 4x the episodes of a quarter
# the length (mpc-starts); det and stoch ensembles x 3 seeds, 12k updates, each final model planned on 2
# full episodes with the torch CUDA-graph planner and scored on the test splits of all three sources
# pooled (mse_pooled: all three sources, whichever command trains the model), and the true model; then
# the report. One ablation command per task evaluates them all; --workers jobs at a time (default 6).
# --models det (or stoch) runs one kind of ensemble on the three sources and no true-model rows; the
# other kind can follow into the same OUT_DIR later, reusing its datasets.
#
#   bash scripts/data-source-small.sh OUT_DIR [--workers N] [--learner-precision P] [--models det|stoch] [TASK ...]
#                                          # default: 6 workers, fp32, every model,
#                                          # cartpole-swingup finger-spin walker-walk
#
# The learner's models are trained first, alone (--train-only), then the rest; the evaluations start once
# every model of the command is trained. On an NVIDIA H100 (2026-12-22) walker-walk's learner jobs took
# 6 min and its mpc and mpc-starts jobs 16 min beside another study (the published run went by source,
# with --settings); finger-spin's det jobs in one command (2026-12-24, 9 workers, before the learner went
# first) trained the mpc and mpc-starts models in 7-8 min and the learner's, beside them, in 15 min.
# Needs one CUDA GPU; every command resumes where it stopped when run again.
set -euo pipefail
usage="usage: bash scripts/data-source-small.sh OUT_DIR [--workers N] [--learner-precision P] [--models det|stoch] [TASK ...]"
store=${1:?$usage}
shift
workers=6
precision=fp32
settings=()
learner=("det learner" "stoch learner")
while [ $# -gt 0 ]; do
  case $1 in
    --workers) workers=${2:?--workers needs a number}; shift 2 ;;
    --learner-precision) precision=${2:?--learner-precision needs one of fp32 tf32 fp16 bf16}; shift 2 ;;
    --models)
      case ${2:-} in
        det|stoch) settings=(--settings "$2 mpc" "$2 learner" "$2 mpc-starts"); learner=("$2 learner"); shift 2 ;;
        *) echo "$usage" >&2; echo "--models ${2:-(none)} is not allowed; allowed: det, stoch" >&2; exit 2 ;;
      esac ;;
    --*) echo "$usage" >&2; echo "unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(cartpole-swingup finger-spin walker-walk)
common=(--seeds 3 --scale small --device cuda --train-cuda-graph --learned-backend torch-graph
        --learner-precision "$precision" --no-progress --out "$store")
for task in "${tasks[@]}"; do
  # The learner's rounds (a chain of four trainings and collections) and its final models first, alone:
  # run beside the other trainings they finish last, and every evaluation waits for the last model.
  python -m warpmb.ablate data-source --tasks "$task" "${common[@]}" --workers 3 --train-only \
    --settings "${learner[@]}"
  python -m warpmb.ablate data-source --tasks "$task" "${common[@]}" --workers "$workers" \
    ${settings[@]+"${settings[@]}"}
done
python -m warpmb.report "$store"
