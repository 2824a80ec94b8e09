#!/bin/bash
# usage: probe.sh MODEL_PT > log
source /tmp/ci-venv/bin/activate
cd /work/main
E=/tmp/study/penwalker/evals
echo "#### $1"
for spec in "walker-walk-a17f932a440861c8 episode_0 200,400,600,800 lambda0" "walker-walk-a17f932a440861c8 episode_1 300,500,700,900 lambda0" "walker-walk-b2307e8376a8f980 episode_0 300,500 lambda3" "walker-walk-b2307e8376a8f980 episode_1 300,500,700,900 lambda3"; do
  set -- "$1" $spec
  echo "== $5/$3.npz"
  OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 WARP_CACHE_PATH=/tmp/wcache nice python tools/plan_disagreement.py "$1" $E/$2/u00012000/$3.npz --steps $4 --true --field height 2>&1 | grep -v CUDA
done
