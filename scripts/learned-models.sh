#!/usr/bin/env bash
# Reproduces "First learned models on full episodes, 2026-12-13" (docs/results.md): on cartpole-swingup,
# finger-spin, ball_in_cup-catch and walker-walk, datasets of five levels (20 episodes of 500 steps
# each), the paper's deterministic ensembles (training seeds 0, 1, 2) and stochastic ensembles (seed 0)
# trained for 12k updates, then 5 full episodes per checkpoint (--seed 0) planned through the Warp
# planner, and the tables of it all (OUT_DIR/runs.md). About 40 minutes on one H100 or H200 (collection
# ~5 min, the 16 trainings at once ~6 min, four evaluation waves of 4 checkpoints ~5-8 min each), plus
# kernel compiles on a fresh machine.
#   bash scripts/learned-models.sh OUT_DIR     # OUT_DIR/data, OUT_DIR/models, OUT_DIR/eval, OUT_DIR/runs.md
set -euo pipefail
dir=${1:?usage: bash scripts/learned-models.sh OUT_DIR}
tasks=(cartpole-swingup finger-spin ball_in_cup-catch walker-walk)
models=(det-s0 det-s1 det-s2 stoch-s0)   # <model>-s<training seed>

run_all() {  # run_all: waits for every job started since the last call; fails if one did
  for p in "${pids[@]}"; do wait "$p"; done
  pids=()
}
pids=()
for t in "${tasks[@]}"; do
  python -m warpmb.collect --task "$t" --source mpc --episodes 100 --max-steps 500 --device cuda --out "$dir/data/$t" \
    --no-progress &
  pids+=($!)
done
run_all

mkdir -p "$dir/models"
for t in "${tasks[@]}"; do
  for ms in "${models[@]}"; do
    python -m warpmb.train --task "$t" --data "$dir/data/$t" --model "${ms%-s*}" --seed "${ms##*-s}" \
      --updates 12000 --device cuda --out "$dir/models/$t-$ms.pt" --no-progress &
    pids+=($!)
  done
done
run_all

for ms in "${models[@]}"; do   # one checkpoint per task at a time: planning is GPU-throughput bound
  for t in "${tasks[@]}"; do
    python -m warpmb.evaluate --task "$t" --model "$dir/models/$t-$ms.pt" --backend warp-graph \
      --data "$dir/data/$t" --episodes 5 --seed 0 --device cuda --out "$dir/eval/$t-$ms" --no-progress &
    pids+=($!)
  done
  run_all
done
python -m warpmb.diagnose summarize_runs "$dir" --out "$dir/runs.md"
