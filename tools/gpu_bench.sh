#!/usr/bin/env bash
# The closing benchmark of a GPU session (quiet GPU: run it after tools/gpu_full.sh's pipeline is done)
# plus the session's files: $OUT/bench/{bench.json,bench.md}, $OUT/runs.md (tools/summarize_runs.py),
# $OUT/logs.txt, $OUT/results.tgz (summaries, level metadata, loss curves); then TF32 into $OUT/bench_tf32.
# RUNS [/tmp/runs]: the run whose files come first (tools/gpu_study.sh: RUNS=/tmp/study).
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
# The run's files first: a later step that hangs or runs out of time must not cost them.
bash "$R/tools/gpu_collect_files.sh"
# Quitting MPS waits for its clients: only when the pipeline's processes are gone, and never for long.
if ! pgrep -f "warpmb\.(collect|train|evaluate|ablate|warmup|bench)" > /dev/null; then
  echo quit | CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe timeout 10 nvidia-cuda-mps-control 2>/dev/null; sleep 1
else
  echo "pipeline processes still running: the bench shares the GPU with them (timings not clean)"
fi
timeout ${BENCH_TIMEOUT:-330} python -m warpmb.bench --device cuda --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} \
  --envs 1 16 64 --tiling ${TILINGS:-auto 8,64,128 8,128,256 16,64,256} \
  --impls ${IMPLS:-learned/warp-graph learned/torch-compile learned/torch-graph learned/torch-eager} --out "$OUT/bench" 2>&1 \
  | grep -v "^bench:" | tail -90
# TF32 (issue 3's lower-precision option), Warp against torch at the same precision; BENCH_TF32=0 skips it.
if [ "${BENCH_TF32:-1}" = 1 ]; then  # (the two timeouts and the copies stay inside one 600 s call)
  timeout ${BENCH_TF32_TIMEOUT:-180} python -m warpmb.bench --device cuda \
    --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} --envs 1 16 64 --precision tf32 \
    --impls ${TF32_IMPLS:-learned/warp-graph learned/torch-compile learned/torch-graph} --out "$OUT/bench_tf32" 2>&1 \
    | grep -v "^bench:" | tail -30
fi
