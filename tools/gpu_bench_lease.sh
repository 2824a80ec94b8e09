#!/usr/bin/env bash
# Issue 3 alone in a short lease, two calls after staging (each under 600 s), or `one` call: the warm-ups
# with two new tilings (NEW_TILINGS [8,64,256 32,32,256]: half the chunk iterations at B = 1, and the
# 32-row block of WARPMB_MIN_BLOCKS=2), the fp32 bench of auto
# and them, TF32, and the ncu profile:
#   bash tools/gpu_bench_lease.sh sweep   compiles every kernel the benchmark times, one process per (task,
#       tiling) so the compiles run in parallel (tests/test_gpu.py's TF32 and CUDA-graph training tests beside them), then
#       tools/gpu_bench.sh's fp32 tiling sweep into $OUT/bench
#   bash tools/gpu_bench_lease.sh rest    the same Warp rollout compiled as Warp's own choice
#       (WARPMB_CUDA_OUTPUT=auto, $OUT/bench_auto) beside the default cubin, the TF32 bench
#       ($OUT/bench_tf32), then tools/gpu_ncu.sh, and the GPU tests' log
# From the repo root on the GPU machine. BENCH_TASKS [walker-walk cartpole-swingup], NEW_TILINGS
# [8,64,128 8,128,256 16,64,256], WARM_TIMEOUT [220] seconds, TORCH_COMPILE [1] (0: no torch.compile warm-up;
# then leave it out of IMPLS and TF32_IMPLS, which tools/gpu_bench.sh takes; BENCH_TF32=0 skips the TF32 bench and its
# torch.compile warm-up). TF32 is probed first, one process
# per tiling (tools/tf32_probe.py, TF32_TILINGS [8,32,256 64,32,256]); if any probe dies, the TF32
# bench is skipped and compute-sanitizer's memcheck of the first failing one goes to $OUT/tf32_memcheck.log.
# `one` ends with tools/gpu_ncu.sh (NCU_ONE [1], NCU_TIMEOUT [80] s per profile) when its call has time left.
# AUTO_OUTPUT [1; 0 in `one`]: also Warp's own CUDA output as $OUT/bench_auto (on the H100 of 2026-12-16,
# driver 13.0, it equalled the default cubin).
# STAGE_AB [0; 1 in `one`]: also the rollout with STAGE_AB_ROWS [0 = whole chunks, the code before 2026-12-16;
# 16 in `one`] weight rows staged at a time (WARPMB_STAGE_ROWS) as $OUT/bench_stage<ROWS>, at auto and
# STAGE_AB_TILINGS [auto; "auto 8,64,256" in `one`: half the L2 round trips per chunk, with 225 and 240
# registers and no spills for walker's 8x32x256 and 8x64x256].
# GEMM_AB [1 in `one`]: also the rollout with cuBLASDx instead of the default scalar GEMM (WARPMB_GEMM=mathdx)
# as $OUT/bench_mathdx. MINB_AB [1 in `one`]: also auto and 32,32,256 with the register cap of two blocks
# per SM (WARPMB_MIN_BLOCKS=2) as $OUT/bench_minblocks2. `one` runs the GPU tests TESTS_K ["tf32 or
# rollout_on_cuda or cuda_graph_training"] beside the warm-ups.
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
export BENCH_TASKS=${BENCH_TASKS:-walker-walk cartpole-swingup}  # tools/gpu_bench.sh times the same tasks
TASKS_=$BENCH_TASKS
rm -rf /tmp/benchwarm && mkdir -p /tmp/benchwarm /tmp/study/logs
warm() {  # warm NAME ARGS...: one warm-up process in the background (not niced: nothing else runs); its log ends "rc N"
  local name=$1; shift
  (timeout ${WARM_TIMEOUT:-220} "$@" > /tmp/benchwarm/$name.log 2>&1; echo "rc $?" >> /tmp/benchwarm/$name.log) &
}
warm_env() {  # warm_env NAME VAR=VALUE TASK [TILINGS]: the warm-up of TASK (TILINGS [auto]) under one setting (for bench_env)
  warm $3-$1 env "$2" python -m warpmb.warmup --device cuda --tasks $3 --models det --no-true --envs 1 16 64 --tiling ${4:-auto}
}
bench_env() {  # bench_env NAME TIMEOUT VAR=VALUE [TILINGS]: the fused rollout (TILINGS [auto]) under one setting, into $OUT/NAME
  env "$3" timeout $2 python -m warpmb.bench --device cuda --tasks $TASKS_ --envs 1 16 64 \
    --tiling ${4:-auto} --impls learned/warp-graph --out "$OUT/$1" 2>&1 | grep -v "^bench:" | tail -16
}
bench_auto() { bench_env bench_auto $1 WARPMB_CUDA_OUTPUT=auto; }  # Warp's own CUDA output beside the cubin
tests_back() {  # the GPU tests' log into $OUT
  cp /tmp/study/logs/test_gpu.log "$OUT/" 2>/dev/null; tail -5 /tmp/study/logs/test_gpu.log
}
MODE=${1:-sweep}
[ "$MODE" = one ] && { NEW_TILINGS=${NEW_TILINGS-8,64,256 32,32,256}; WARM_TIMEOUT=${WARM_TIMEOUT:-200}; AUTO_OUTPUT=${AUTO_OUTPUT:-0}
  STAGE_AB=${STAGE_AB:-1}; STAGE_AB_ROWS=${STAGE_AB_ROWS:-16}; STAGE_AB_TILINGS=${STAGE_AB_TILINGS:-auto 8,64,256}; GEMM_AB=${GEMM_AB:-1}; MINB_AB=${MINB_AB:-1}; TESTS_K=${TESTS_K-tf32 or rollout_on_cuda or cuda_graph_training}; }
case "$MODE" in
sweep|one)
  t0=$(date +%s)
  (timeout ${WARM_TIMEOUT:-220} python -m pytest tests/test_gpu.py -q -p no:cacheprovider -k "${TESTS_K:-tf32 or cuda_graph_training}" \
     > /tmp/study/logs/test_gpu.log 2>&1; echo "rc $?" >> /tmp/study/logs/test_gpu.log) &
  for t in $TASKS_; do
    for tl in auto ${NEW_TILINGS-8,64,128 8,128,256 16,64,256}; do
      warm $t-$tl python -m warpmb.warmup --device cuda --tasks $t --models det --no-true --envs 1 16 64 --tiling $tl
    done
    for tl in ${TF32_TILINGS-8,32,256 64,32,256}; do  # one process per TF32 tiling: a crash poisons its context
      warm $t-tf32-$tl python "$R/tools/tf32_probe.py" $t $tl
    done
    [ "${AUTO_OUTPUT:-1}" = 1 ] && warm_env auto-output WARPMB_CUDA_OUTPUT=auto $t
    [ "${STAGE_AB:-0}" = 1 ] && warm_env stage${STAGE_AB_ROWS:-0} WARPMB_STAGE_ROWS=${STAGE_AB_ROWS:-0} $t "${STAGE_AB_TILINGS:-auto}"
    [ "${GEMM_AB:-0}" = 1 ] && warm_env mathdx WARPMB_GEMM=mathdx $t
    [ "${MINB_AB:-0}" = 1 ] && warm_env minblocks2 WARPMB_MIN_BLOCKS=2 $t "auto 32,32,256"
  done
  [ "${TORCH_COMPILE:-1}" = 1 ] && for pr in fp32 $([ "${BENCH_TF32:-1}" = 0 ] || echo tf32); do  # torch.compile's shapes into inductor's disk cache (TF32's only for its bench)
    warm torch-compile-$pr python -m warpmb.bench --device cuda --tasks $TASKS_ --envs 1 16 64 --repeats 1 \
      --impls learned/torch-compile --precision $pr --out /tmp/prebench-$pr
  done
  wait  # the warm-ups and the tests: the timings below run on a quiet GPU
  echo "warm-ups done in $(( $(date +%s) - t0 )) s"; tail -qn 2 /tmp/benchwarm/*.log | cut -c1-160
  cp /tmp/benchwarm/*.log /tmp/study/logs/
  tf32_slow=$(grep -l "^rc 124" /tmp/benchwarm/*-tf32-*.log 2>/dev/null)
  tf32_bad=$(grep -L -e " ok " -e "^rc 124" /tmp/benchwarm/*-tf32-*.log 2>/dev/null)
  [ -n "$tf32_slow$tf32_bad" ] && BENCH_TF32=0  # the TF32 bench would compile again, or die at the crashing launch
  [ -n "$tf32_slow" ] && echo "TF32 probes out of time (the TF32 bench is skipped): $tf32_slow"
  if [ -n "$tf32_bad" ]; then
    echo "TF32 probes that died (the TF32 bench is skipped): $tf32_bad"
    for f in $tf32_bad; do grep -m3 -E "rror|illegal|bad" "$f"; done
    f=$(basename ${tf32_bad%% *} .log); t=${f%-tf32-*}; tl=${f##*-tf32-}  # the first failing task and tiling
    if [ -n "$(command -v compute-sanitizer)" ]; then
      timeout ${SANITIZER_TIMEOUT:-120} compute-sanitizer --tool memcheck --print-limit 3 python "$R/tools/tf32_probe.py" \
        $t $tl --particles 8 --steps 2 > "$OUT/tf32_memcheck.log" 2>&1; tail -30 "$OUT/tf32_memcheck.log"
    fi
  fi
  BENCH_TF32=${BENCH_TF32:-1}  # 1 unless a probe died (or the caller chose)
  if [ "$MODE" = sweep ]; then
    cd "$R" && RUNS=/tmp/study BENCH_TF32=0 BENCH_TIMEOUT=${BENCH_TIMEOUT:-300} bash tools/gpu_bench.sh
  else
    (cd "$R" && RUNS=/tmp/study TILINGS="auto $NEW_TILINGS" BENCH_TF32=$BENCH_TF32 BENCH_TIMEOUT=${BENCH_TIMEOUT:-180} \
      BENCH_TF32_TIMEOUT=${BENCH_TF32_TIMEOUT:-90} bash tools/gpu_bench.sh)
    [ "$STAGE_AB" = 1 ] && bench_env bench_stage$STAGE_AB_ROWS ${STAGE_TIMEOUT:-50} WARPMB_STAGE_ROWS=$STAGE_AB_ROWS "$STAGE_AB_TILINGS"
    [ "$GEMM_AB" = 1 ] && bench_env bench_mathdx ${MATHDX_TIMEOUT:-50} WARPMB_GEMM=mathdx  # cuBLASDx (the default before 2026-12-16)
    [ "$MINB_AB" = 1 ] && bench_env bench_minblocks2 ${MINB_TIMEOUT:-60} WARPMB_MIN_BLOCKS=2 "auto 32,32,256"  # two blocks per SM
    [ "$AUTO_OUTPUT" = 1 ] && bench_auto ${AUTO_TIMEOUT:-50}
    tests_back
    # What bounds the rollout (issue 3), if the call has time left: NCU_ONE=0 skips it.
    if [ "${NCU_ONE:-1}" = 1 ]; then (cd "$R" && NCU_TIMEOUT=${NCU_TIMEOUT:-80} bash tools/gpu_ncu.sh); fi
  fi
  ;;
rest)
  bench_auto ${AUTO_TIMEOUT:-120}
  timeout 200 python -m warpmb.bench --device cuda --tasks $TASKS_ --envs 1 16 64 --precision tf32 \
    --impls learned/warp-graph learned/torch-compile learned/torch-graph --out "$OUT/bench_tf32" 2>&1 \
    | grep -v "^bench:" | tail -20
  tests_back
  cd "$R" && NCU_TIMEOUT=${NCU_TIMEOUT:-100} bash tools/gpu_ncu.sh
  ;;
*) echo "usage: gpu_bench_lease.sh sweep|rest|one (got $MODE)" >&2; exit 2 ;;
esac
