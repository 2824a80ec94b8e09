#!/usr/bin/env bash
# Reproduces "det-vs-stoch at the small scale (the paper's Fig. 2), NVIDIA H200, 2026-12-20" (docs/results.md; README's first table): Fig. 2
# at a tenth of its data on cartpole-swingup, finger-spin and walker-walk. Collects each task's five
# levels (20 episodes of 500 steps each), trains the det and stoch ensembles of 3 seeds for 12k updates,
# plans with each final model on 2 full episodes (cartpole 1000, finger 2000, walker 2500 control steps;
# Warp planner under a CUDA graph), runs the true model beside them (seed 0) and draws the report. The
# published run (H200, 2026-12-20) planned 1000-step episodes and took about 20 minutes (collection
# 2-4 min, the 18 trainings at once 4-5 min, the evaluations 2-5 min); full episodes make finger's and
# walker's evaluations 2-2.5x as long. Add several minutes of kernel compiles on a fresh machine
# (python -m warpmb.warmup beforehand, or --aot on another machine).
#   bash scripts/det-vs-stoch-small.sh OUT_DIR     # OUT_DIR/data, OUT_DIR/ablate (records), OUT_DIR/report
set -euo pipefail
dir=${1:?usage: bash scripts/det-vs-stoch-small.sh OUT_DIR}
tasks=(cartpole-swingup finger-spin walker-walk)

pids=()
for t in "${tasks[@]}"; do
  python -m warpmb.collect --task "$t" --source mpc --episodes 100 --max-steps 500 --device cuda --out "$dir/data/$t" \
    --no-progress &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

python -m warpmb.ablate det-vs-stoch --tasks "${tasks[@]}" --seeds 3 --scale small --settings det stoch \
  --snapshot-every 12000 --device cuda --workers 18 --data-root "$dir/data" --out "$dir/ablate" --no-progress
python -m warpmb.ablate det-vs-stoch --tasks "${tasks[@]}" --seeds 1 --scale small --settings true \
  --device cuda --workers 3 --out "$dir/ablate" --no-progress
python -m warpmb.report "$dir/ablate" --out "$dir/report"
