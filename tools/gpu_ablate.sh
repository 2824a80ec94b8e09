#!/usr/bin/env bash
# Issue 5's GPU run in one lease, detached: collect the small-scale datasets (tools/gpu_pipeline.sh,
# STAGES=collect), run an ablation on them with a process pool sharing the GPU through CUDA MPS,
# draw the report. Then waits up to WAIT seconds; poll with `bash tools/gpu_wait.sh /tmp/abl-runs S`,
# which also brings RUNS_DIR's results back. From the repo root on the GPU machine, after staging:
#   bash tools/gpu_ablate.sh            # EXPERIMENT [det-vs-stoch], TASKS, SEEDS [3], SCALE [small],
#                                       # SETTINGS [det stoch] (labels without spaces), WORKERS [6],
#                                       # DEVICE [cuda]
set -u
R=$PWD
source "$R/tools/device_setup.sh"
cd /tmp/pkg
RUNS=${RUNS:-/tmp/abl-runs}
EXPERIMENT=${EXPERIMENT:-det-vs-stoch}
export TASKS=${TASKS:-cartpole-swingup finger-spin walker-walk}
DEVICE=${DEVICE:-cuda}
mkdir -p "$RUNS/logs"
cat > "$RUNS/run.sh" <<EOS
set -u
STAGES=collect DONE_STAGE=collected DEVICE=$DEVICE bash "$R/tools/gpu_pipeline.sh" "$RUNS" > "$RUNS/logs/pipeline.log" 2>&1
echo "ablate \$(date +%s)" >> "$RUNS/stage"
export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
python -m warpmb.ablate $EXPERIMENT --tasks $TASKS --seeds ${SEEDS:-3} --scale ${SCALE:-small} \\
  --settings ${SETTINGS:-det stoch} --device $DEVICE --workers ${WORKERS:-6} --data-root "$RUNS/data" \\
  --out "$RUNS/ablate" --no-progress > "$RUNS/logs/ablate.log" 2>&1
python -m warpmb.report "$RUNS/ablate" > "$RUNS/logs/report.log" 2>&1
(cd "$RUNS/ablate" && tar czf "$RUNS/report.tgz" report records)
echo "done \$(date +%s)" >> "$RUNS/stage"
EOS
# RUNS/stage: warm, collect, collected (the pipeline), ablate, done.
setsid nohup bash "$RUNS/run.sh" > "$RUNS/logs/run.log" 2>&1 < /dev/null &
sleep 5
bash "$R/tools/gpu_wait.sh" "$RUNS" "${WAIT:-500}" ablate
