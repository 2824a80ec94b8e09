#!/usr/bin/env bash
# The closing benchmark of a GPU session (quiet GPU: run it after tools/gpu_full.sh's pipeline is done)
# plus the session's files: $OUT/bench/{bench.json,bench.md}, $OUT/runs.md (tools/summarize_runs.py),
# $OUT/logs.txt, $OUT/results.tgz (summaries, level metadata, loss curves).
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
echo quit | CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe nvidia-cuda-mps-control 2>/dev/null; sleep 1
python "$R/tools/summarize_runs.py" /tmp/runs --out "$OUT/runs.md" > /dev/null
(cd /tmp && tar czf "$OUT/results.tgz" runs/eval/*/summary.json runs/data/*/meta.json runs/models/*.losses.json \
  runs/models/*.png runs/stage 2>/dev/null)
{ for f in /tmp/runs/logs/*.log /tmp/logs/*.log; do echo "== $f"; tail -c 800 "$f"; echo; done; } > "$OUT/logs.txt"
timeout ${BENCH_TIMEOUT:-400} python -m warpmb.bench --device cuda --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} \
  --envs 1 16 64 --tiling ${TILINGS:-16,16,128 8,32,128 64,32,256 8,64,128 8,128,256 16,64,256 64,64,256} \
  --impls learned/warp-graph learned/torch-compile learned/torch-graph learned/torch-eager --out "$OUT/bench" 2>&1 \
  | grep -v "^bench:" | tail -90
