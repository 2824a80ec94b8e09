#!/usr/bin/env bash
# The learning study in one lease, detached (issues 4 and 5): collect the small-scale datasets
# (tools/gpu_pipeline.sh, STAGES=collect; levels already in RUNS/data are kept, so datasets brought
# along with `carry` skip it: `mkdir -p /tmp/study && cp -r .data /tmp/study/data` in an earlier
# call); run an ablation (EXPERIMENT [det-vs-stoch], SETTINGS [det stoch]) at the small scale on them
# with a process pool under CUDA MPS, the true model beside it (TRUE_SETTING [true], one seed; empty:
# none); and plan with each final learned model on full episodes as soon as it exists
# (tools/eval_finals.py, seed 0 first). The ablation trains every model first (TRAIN_WORKERS at
# once), from CUDA graphs if tests/test_gpu.py finds them equal to eager training here. Then waits up
# to WAIT seconds; poll with `bash tools/gpu_wait.sh /tmp/study S`, which brings the results back each
# time (records, eval summaries, dataset metadata, logs; DATA_BACK=1 the datasets too); draw the
# report here from the records with python -m warpmb.report. From the repo root on the GPU machine,
# after staging. Environment: TASKS [cartpole-swingup finger-spin ball_in_cup-catch walker-walk],
# SEEDS [3], WORKERS [12], TRAIN_WORKERS [24], FINAL_SEEDS [0 1 2], FINAL_MODELS [det stoch; empty: no
# final-model episodes],
# ABLATE_ARGS [none; e.g. --snapshot-every 12000: the final model only] for the learned models' ablate,
# FINAL_EPISODES [5], FINAL_STEPS
# [full episode], FINAL_CONCURRENCY [4], SCALE [small], DEVICE [cuda], WAIT [500], GRAPH_TEST [1; 0 skips
# the CUDA-graph training test and trains eagerly], COLLECT_BACKEND (see gpu_pipeline.sh); BENCH_WARM [1]
# compiles tools/gpu_bench.sh's kernels (BENCH_TASKS, NEW_TILINGS, both precisions) niced beside it;
# THEN ['EXPERIMENT|SETTING|SETTING;EXPERIMENT|...', e.g. 'beta-nll|stoch beta=0.5;disagreement-penalty|det
# penalty=1'; every entry names its settings] runs more ablations on the same store and tasks once the first is done, all at once
# (THEN_WORKERS [6] jobs each; stage "then" when they are done).
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
RUNS=${RUNS:-/tmp/study}
export TASKS=${TASKS:-cartpole-swingup finger-spin ball_in_cup-catch walker-walk}
mkdir -p "$RUNS/logs"
cat > "$RUNS/run.sh" <<EOS
set -u
export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log  # every process an MPS client
mkdir -p /tmp/mps-pipe /tmp/mps-log
[ "${DEVICE:-cuda}" = cuda ] && { pgrep -f nvidia-cuda-mps-control > /dev/null || nvidia-cuda-mps-control -d; }
# CUDA-graph training for the ablation only if it equals eager training here (tests/test_gpu.py;
# GRAPH_TEST=0 skips the test and trains eagerly: with datasets carried along, the stage would wait on it).
[ "${GRAPH_TEST:-1}" = 1 ] && (timeout 420 python -m pytest tests/test_gpu.py -q -k cuda_graph_training > "$RUNS/logs/test-graph-training.log" 2>&1 \
  && touch "$RUNS/graph-training-ok") &
STAGES=collect DONE_STAGE=collected WARM_ENVS="2 5" DEVICE=${DEVICE:-cuda} bash "$R/tools/gpu_pipeline.sh" "$RUNS" > "$RUNS/logs/pipeline.log" 2>&1
wait
if [ "${BENCH_WARM:-1}" = 1 ] && [ "${DEVICE:-cuda}" = cuda ]; then  # niced: compile what tools/gpu_bench.sh times later (fresh machines compile all)
  for t in ${BENCH_TASKS:-cartpole-swingup walker-walk}; do
    nice -n 10 python -m warpmb.warmup --device cuda --tasks \$t --models det --no-true --envs 1 16 64 \
      --tiling auto ${NEW_TILINGS:-8,64,128 8,128,256 16,64,256} > "$RUNS/logs/benchwarm-\$t-fp32.log" 2>&1 &
    nice -n 10 python -m warpmb.warmup --device cuda --tasks \$t --models det --no-true --envs 1 16 64 \
      --precision tf32 > "$RUNS/logs/benchwarm-\$t-tf32.log" 2>&1 &
  done
  for pr in fp32 tf32; do  # torch.compile's shapes into inductor's disk cache
    nice -n 10 python -m warpmb.bench --device cuda --tasks ${BENCH_TASKS:-cartpole-swingup walker-walk} --envs 1 16 64 \
      --repeats 1 --impls learned/torch-compile --precision \$pr --out /tmp/prebench-\$pr \
      > "$RUNS/logs/benchwarm-torch-compile-\$pr.log" 2>&1 &
  done
fi
TG=""; [ -e "$RUNS/graph-training-ok" ] && ! grep -q skipped "$RUNS/logs/test-graph-training.log" && TG=--train-cuda-graph
echo "ablate \$(date +%s) \$TG" >> "$RUNS/stage"
export OMP_NUM_THREADS=2
python -m warpmb.ablate ${EXPERIMENT:-det-vs-stoch} --tasks $TASKS --seeds ${SEEDS:-3} --scale ${SCALE:-small} --settings ${SETTINGS:-det stoch} \\
  --device ${DEVICE:-cuda} --workers ${WORKERS:-12} --train-workers ${TRAIN_WORKERS:-24} \$TG --data-root "$RUNS/data" --out "$RUNS/ablate" --no-progress ${ABLATE_ARGS:-} \\
  > "$RUNS/logs/ablate.log" 2>&1 &
apid=\$!
[ -n "${TRUE_SETTING-true}" ] && python -m warpmb.ablate ${EXPERIMENT:-det-vs-stoch} --tasks $TASKS --seeds 1 --scale ${SCALE:-small} --settings ${TRUE_SETTING-true} --device ${DEVICE:-cuda} \\
  --workers 4 --out "$RUNS/ablate" --no-progress > "$RUNS/logs/ablate-true.log" 2>&1 &
tpid=\$!
epid=
[ -n "${FINAL_MODELS-det stoch}" ] && { python "$R/tools/eval_finals.py" "$RUNS/ablate" "$RUNS" --data-root "$RUNS/data" --seeds ${FINAL_SEEDS:-0 1 2} --models ${FINAL_MODELS-det stoch} \\
  --episodes ${FINAL_EPISODES:-5} ${FINAL_STEPS:+--max-steps $FINAL_STEPS} --device ${DEVICE:-cuda} --concurrency ${FINAL_CONCURRENCY:-4} --wait-pid \$apid > "$RUNS/logs/eval_finals.log" 2>&1 &
  epid=\$!; }
wait \$apid \$tpid
echo "ablated \$(date +%s)" >> "$RUNS/stage"
n=0; thpids=
while IFS='|' read -r -a spec; do  # THEN: more experiments on the same store, all at once
  [ \${#spec[@]} -gt 0 ] || continue; n=\$((n + 1))
  python -m warpmb.ablate \${spec[0]} --tasks $TASKS --seeds ${SEEDS:-3} --scale ${SCALE:-small} --settings "\${spec[@]:1}" \\
    --device ${DEVICE:-cuda} --workers ${THEN_WORKERS:-6} \$TG --data-root "$RUNS/data" --out "$RUNS/ablate" --no-progress ${ABLATE_ARGS:-} \\
    > "$RUNS/logs/then-\$n-\${spec[0]}.log" 2>&1 &
  thpids="\$thpids \$!"
done < <(printf '%s\n' "${THEN:-}" | tr ';' '\n')
[ -n "\$thpids" ] && wait \$thpids
echo "then \$(date +%s)" >> "$RUNS/stage"
[ -n "\$epid" ] && wait \$epid
echo "finals \$(date +%s)" >> "$RUNS/stage"
for m in ${TF32_EVAL-walker-walk-det-s0 cartpole-swingup-det-s0}; do  # the same models planned with TF32 matmuls
  t=\$(echo \$m | sed -E 's/-(det|stoch)-s[0-9]+\$//')
  [ -e "$RUNS/models/\$m.pt" ] && python -m warpmb.evaluate --task \$t --model "$RUNS/models/\$m.pt" --precision tf32 \
    --data "$RUNS/data/\$t" --episodes ${FINAL_EPISODES:-5} ${FINAL_STEPS:+--max-steps $FINAL_STEPS} --device ${DEVICE:-cuda} --seed 0 --no-progress \
    --out "$RUNS/eval/\$m-tf32" > "$RUNS/logs/eval-\$m-tf32.log" 2>&1 &
done
wait
echo "done \$(date +%s)" >> "$RUNS/stage"
EOS
# RUNS/stage: start (twice: here and the pipeline's), warm, collect, collected (the pipeline), ablate, ablated, then, finals, done (after the TF32 evaluations
# of TF32_EVAL [walker-walk-det-s0 cartpole-swingup-det-s0]).
echo "start $(date +%s)" >> "$RUNS/stage"  # tools/gpu_wait.sh reads the stages after the last start
setsid nohup bash "$RUNS/run.sh" > "$RUNS/logs/run.log" 2>&1 < /dev/null &
sleep 5
bash "$R/tools/gpu_wait.sh" "$RUNS" "${WAIT:-500}" ablate
