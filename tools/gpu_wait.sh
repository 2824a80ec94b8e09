#!/usr/bin/env bash
# Waits up to SECONDS for RUNS_DIR/stage to reach STAGE (default done) since its last start line, then prints the stage, failed
# logs and the tail of the newest logs, and (with $OUT set, on the device) copies the results into $OUT
# (tools/gpu_collect_files.sh). For polling a detached tools/gpu_pipeline.sh run:
#   bash tools/gpu_wait.sh RUNS_DIR SECONDS [STAGE]
here=$(cd "$(dirname "$0")" && pwd)
runs=${1:?usage: gpu_wait.sh RUNS_DIR SECONDS [STAGE]}
end=$((SECONDS + ${2:-60}))
want=${3:-done}
reached() {  # STAGE written since the last "start" (a second run in RUNS_DIR appends to its stage file)
  awk -v w="$want" '$1 == "start" { f = 0 } $1 == w { f = 1 } END { exit !f }' "$runs/stage" 2>/dev/null; }
while [ $SECONDS -lt $end ] && ! reached; do sleep 5; done
echo "== stages:"; cat "$runs/stage" 2>/dev/null
grep -lE "Traceback" "$runs"/logs/*.log 2>/dev/null | while read -r f; do  # (a retried training shows here too)
  echo "== Traceback in $f"; tail -c 1500 "$f"; done
for f in $(ls -t "$runs"/logs/*.log 2>/dev/null | head -6); do echo "== $f"; tail -c 300 "$f"; echo; done
# Every poll brings back what is finished so far (a lease can end between polls).
if [ -n "${OUT:-}" ]; then RUNS="$runs" bash "$here/gpu_collect_files.sh" > /dev/null 2>&1; fi
exit 0
