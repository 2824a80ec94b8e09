#!/usr/bin/env bash
# Mixed precision validated by planning (docs/performance.md, "Mixed precision"): the same checkpoints
# planned with fp32, fp16 and bf16 matmuls (16-bit weights, inputs and activations, fp32 accumulation,
# state and rewards). Trains the det and stoch ensembles of 3 seeds at the small scale on cartpole-swingup
# and walker-walk (12k updates), plans with each final model on 2 full episodes at each precision (the
# Warp planner under a CUDA graph), runs the true model beside them and draws the report: the question is
# whether each 16-bit reward lies within the seed-to-seed spread of the fp32 ones.
#   bash scripts/precision-study.sh OUT_DIR     # OUT_DIR/data, OUT_DIR/ablate (records), OUT_DIR/report
set -euo pipefail
dir=${1:?usage: bash scripts/precision-study.sh OUT_DIR}
tasks=(cartpole-swingup walker-walk)

pids=()
for t in "${tasks[@]}"; do
  python -m warpmb.collect --task "$t" --source mpc --episodes 100 --max-steps 500 --device cuda --out "$dir/data/$t" \
    --no-progress &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

python -m warpmb.ablate precision --tasks "${tasks[@]}" --seeds 3 --scale small --train-only \
  --device cuda --workers 12 --data-root "$dir/data" --out "$dir/ablate" --no-progress
python -m warpmb.ablate precision --tasks "${tasks[@]}" --seeds 3 --scale small \
  --settings "det fp32" "det fp16" "det bf16" "stoch fp32" "stoch fp16" "stoch bf16" \
  --device cuda --workers 6 --data-root "$dir/data" --out "$dir/ablate" --no-progress
python -m warpmb.ablate precision --tasks "${tasks[@]}" --seeds 1 --scale small --settings true \
  --device cuda --workers 2 --data-root "$dir/data" --out "$dir/ablate" --no-progress
python -m warpmb.report "$dir/ablate" --out "$dir/report"
