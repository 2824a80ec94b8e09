#!/usr/bin/env bash
# The learning agent as the data source (docs/results.md, "Datasets from a learning agent"):
# for each task, five learner rounds (round 0 smooth random actions, rounds 1-4 the CEM agent planning
# on an ensemble trained on the rounds before), then the paper's deterministic and stochastic
# ensembles trained on that dataset (3 seeds, 12k updates, as the small scale) and planned on 2 full
# episodes each (walker 25 s, finger 20 s), and the deterministic ones once more with the first 3 s
# planned by the true model (--true-prefix 300: getting up separated from walking).
#
#   bash scripts/learner-study.sh OUT_DIR [TASK ...]      # default: walker-walk finger-spin
#
# Needs one CUDA GPU. Each dataset is 5 x 50 episodes of 5 s (125k control steps; the paper's budget
# is 500 episodes of 25 s). Finger's rounds plan with 200 particles (the paper's 500 in the evaluation). Every learned model plans with the torch CUDA-graph planner (--backend torch-graph: at
# the rounds' 100 environments the faster one for walker, docs/performance.md). Every command resumes
# where it stopped when run again.
set -euo pipefail
out=${1:?usage: bash scripts/learner-study.sh OUT_DIR [TASK ...]}
shift
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(walker-walk finger-spin)
for task in "${tasks[@]}"; do
  d="$out/$task"
  case "$task" in
    finger-spin) budget=(--episodes 250 --learner-particles 200) ;;
    *) budget=(--episodes 250) ;;
  esac
  python -m warpmb.collect --task "$task" --source learner --out "$d/data" --max-steps 500 "${budget[@]}" \
    --learner-backend torch-graph --no-progress
  pids=()
  for model in det stoch; do
    for seed in 0 1 2; do
      (
        python -m warpmb.train --task "$task" --data "$d/data" --model "$model" --seed "$seed" --updates 12000 \
          --cuda-graph --out "$d/models/$model-seed$seed.pt" --no-progress
        python -m warpmb.evaluate --task "$task" --model "$d/models/$model-seed$seed.pt" --episodes 2 \
          --seed "$seed" --backend torch-graph --out "$d/eval/$model-seed$seed" --no-progress
        if [ "$model" = det ]; then
          python -m warpmb.evaluate --task "$task" --model "$d/models/$model-seed$seed.pt" --episodes 2 \
            --seed "$seed" --backend torch-graph --true-prefix 300 --true-backend mujoco-c --out "$d/eval/$model-seed$seed-true300" \
            --no-progress
        fi
      ) > "$d/$model-seed$seed.log" 2>&1 &
      pids+=($!)
    done
  done
  for p in "${pids[@]}"; do wait "$p" || { echo "a $task job failed (see $d/*.log)" >&2; failed=1; }; done
done
exit "${failed:-0}"
