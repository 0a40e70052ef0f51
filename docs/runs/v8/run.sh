#!/bin/bash
# Run v8 (issue 17), one chunk: a fresh start, or --resume where RUN holds a checkpoint. Stop a chunk with
# `kill -TERM <gdna pid>`: the step in flight finishes and its checkpoint is written (exit 130).
# Usage: docs/runs/v8/run.sh DATA RUN   (DATA is made here when missing: the command below, 16 min)
set -euo pipefail
DATA=${1:-/work/dev/v8data}
RUN=${2:-/work/dev/v8}
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$DATA/dataset.json" ]; then
  gdna synth --subjects 128 --poses-per-subject 2 --seed 0 --workers 2 --val-fraction 0 --test-fraction 0 \
    --solid-loose --out "$DATA"
fi
RESUME=()
if [ -f "$RUN/checkpoint.pt" ]; then RESUME=(--resume); fi
echo "chunk ${RESUME[*]:-fresh} start $(date +%s) $(date -u +%FT%TZ)" >> "$HERE/chunks.txt"
rc=0
gdna train "$DATA" --out "$RUN" --config "$HERE/../v8.toml" "${RESUME[@]}" || rc=$?
echo "chunk rc $rc end $(date +%s) $(date -u +%FT%TZ)" >> "$HERE/chunks.txt"
exit $rc
