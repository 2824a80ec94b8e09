#!/usr/bin/env bash
# Mixed precision validated by planning (docs/results.md, "Mixed precision by planning"): the same
# checkpoints planned with fp32, fp16 and bf16 matmuls (16-bit weights, inputs and activations, fp32
# accumulation, state and rewards). Trains the det and stoch ensembles of 3 seeds at the small scale on
# cartpole-swingup and walker-walk (12k updates), plans with each final model on 2 full episodes at each
# precision (the Warp planner under a CUDA graph), runs the true model beside them and draws the report:
# the question is whether each 16-bit reward lies within the seed-to-seed spread of the fp32 ones.
# --models det (or stoch) trains and plans one kind of ensemble only; --no-true leaves out the true
# model's rows; --workers sets the evaluations run at a time (default 6; the trainings run 12 at a time).
#
#   bash scripts/precision-study.sh OUT_DIR [--models det|stoch] [--workers N] [--no-true] [TASK ...]
#                                        # OUT_DIR/data, OUT_DIR/ablate (records), OUT_DIR/report;
#                                        # default tasks: cartpole-swingup walker-walk
#
# Needs one CUDA GPU; every command resumes where it stopped when run again.
set -euo pipefail
usage="usage: bash scripts/precision-study.sh OUT_DIR [--models det|stoch] [--workers N] [--no-true] [TASK ...]"
dir=${1:?$usage}
shift
models=(det stoch)
workers=6
true_rows=1
while [ $# -gt 0 ]; do
  case $1 in
    --models)
      case ${2:-} in
        det|stoch) models=("$2"); shift 2 ;;
        *) echo "$usage" >&2; echo "--models ${2:-(none)} is not allowed; allowed: det, stoch" >&2; exit 2 ;;
      esac ;;
    --workers)
      case ${2:-} in
        ''|*[!0-9]*|0) echo "$usage" >&2; echo "--workers ${2:-(none)} is not allowed; allowed: a whole number >= 1" >&2; exit 2 ;;
        *) workers=$2; shift 2 ;;
      esac ;;
    --no-true) true_rows=0; shift ;;
    --*) echo "$usage" >&2; echo "unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(cartpole-swingup walker-walk)
settings=()
for m in "${models[@]}"; do settings+=("$m fp32" "$m fp16" "$m bf16"); done

pids=()
for t in "${tasks[@]}"; do
  python -m warpmb.collect --task "$t" --source mpc --episodes 100 --max-steps 500 --device cuda --out "$dir/data/$t" \
    --no-progress &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

ablate=(python -m warpmb.ablate precision --tasks "${tasks[@]}" --scale small --device cuda --data-root "$dir/data" \
        --out "$dir/ablate" --no-progress)
"${ablate[@]}" --seeds 3 --train-only --settings "${settings[@]}" --workers 12
"${ablate[@]}" --seeds 3 --settings "${settings[@]}" --workers "$workers"
[ "$true_rows" = 0 ] || "${ablate[@]}" --seeds 1 --settings true --workers 2
python -m warpmb.report "$dir/ablate" --out "$dir/report"
