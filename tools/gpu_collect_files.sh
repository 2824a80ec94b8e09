#!/usr/bin/env bash
# Copies a tools/gpu_pipeline.sh (or gpu_study.sh) run's results into $OUT (at most 8 files come back): runs.md (the
# tables), results.tgz (summaries, dataset metadata, loss curves, logs,
# an ablation store's records) and models.tgz.* (the
# checkpoints named in MODELS_BACK [walker-walk-det-s0], in 15 MB pieces: checkpoints hold Adam's
# state too, a finger 4x512 ensemble ~48 MB, so only a few fit the 64 MB that may come back).
set -u
R=$(cd "$(dirname "$0")/.." && pwd)
RUNS=${RUNS:-/tmp/runs}
python "$R/tools/summarize_runs.py" "$RUNS" --out "$OUT/runs.md" > /dev/null 2>&1
(cd "$(dirname "$RUNS")" && tar czf "$OUT/results.tgz" --ignore-failed-read "$(basename "$RUNS")"/eval/*/summary.json \
  "$(basename "$RUNS")"/data/*/meta.json "$(basename "$RUNS")"/models/*.json "$(basename "$RUNS")"/logs \
  "$(basename "$RUNS")"/stage \
  "$(basename "$RUNS")"/ablate/records "$(basename "$RUNS")"/ablate/logs /tmp/logs 2>/dev/null)
back=""
for m in ${MODELS_BACK-walker-walk-det-s0}; do
  [ -e "$RUNS/models/$m.pt" ] && back="$back $(basename "$RUNS")/models/$m.pt"
done
[ -n "$back" ] && (cd "$(dirname "$RUNS")" && tar czhf - $back | split -b 15M - "$OUT/models.tgz.")
# DATA_BACK=1: the datasets too (data.tgz.*, 15 MB pieces), when they fit in 45 MB.
if [ "${DATA_BACK:-0}" = 1 ] && [ -d "$RUNS/data" ] && [ ! -e "$OUT/data.tgz.aa" ]; then
  (cd "$(dirname "$RUNS")" && tar czf /tmp/data-back.tgz "$(basename "$RUNS")"/data)
  [ "$(stat -c %s /tmp/data-back.tgz)" -le 47185920 ] && split -b 15M /tmp/data-back.tgz "$OUT/data.tgz."
fi
[ -e "$RUNS/report.tgz" ] && cp "$RUNS/report.tgz" "$OUT/"  # a drawn report, if a run made one
ls -la "$OUT"
