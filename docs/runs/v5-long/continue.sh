#!/bin/bash
# Continue the v5-long run (issue 17) in a later session: rebuild its data if the folder is gone (the synth is
# byte-reproducible and the caches are seeded from their keys, so the checkpoint's scans come back the same), then
# resume from the committed checkpoint. Stop a chunk with `kill -TERM <gdna pid>`: the step in flight finishes and
# its checkpoint is written. Usage: docs/runs/v5-long/continue.sh DATA RUN
set -euo pipefail
DATA=${1:-/work/dev/v5data}
RUN=${2:-/work/dev/v5long}
HERE=$(cd "$(dirname "$0")" && pwd)
if [ ! -f "$DATA/dataset.json" ]; then
  gdna synth --subjects 128 --poses-per-subject 2 --seed 0 --workers 2 --val-fraction 0 --test-fraction 0 --out "$DATA"
fi
if [ ! -f "$RUN/checkpoint.pt" ]; then
  mkdir -p "$RUN" && cp "$HERE/checkpoint.pt" "$RUN/checkpoint.pt" && cp "$HERE/log.jsonl" "$RUN/log.jsonl"
fi
echo "chunk --resume start $(date +%s) $(date -u +%FT%TZ)" >> "$HERE/chunks.txt"
rc=0
gdna train "$DATA" --out "$RUN" --config "$HERE/../v5-long.toml" --resume || rc=$?
echo "chunk --resume rc $rc end $(date +%s) $(date -u +%FT%TZ)" >> "$HERE/chunks.txt"
exit $rc
