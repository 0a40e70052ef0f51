#!/bin/bash
# The detail stage (issue 19) on the default model v5, with and without the GAN term, in chunks.
# Usage: docs/runs/detail-v5/run.sh DATA ROOT STEPS
#   DATA: the v5 model's training data (docs/runs/v8/run.sh makes it); ROOT: holds BASE, ADV and NOADV;
#   STEPS: the --max-steps of this chunk (a run resumes where ROOT/ADV or ROOT/NOADV holds a checkpoint).
# BASE computes the correspondence cache once (3 steps); ADV and NOADV copy it and run side by side, one thread each.
# Stop a chunk with `kill -TERM` on both gdna pids: each finishes its step and writes its checkpoint (exit 130).
set -euo pipefail
DATA=$1
ROOT=$2
STEPS=$3
HERE=$(cd "$(dirname "$0")" && pwd)
MODEL="$HERE/../../../src/gdna_cli/assets/models/default.pt"
CONFIG=${DETAIL_CONFIG:-$HERE/../detail-v5.toml}  # another run: DETAIL_CONFIG and DETAIL_CHUNKS (its stamps)
CHUNKS=${DETAIL_CHUNKS:-$HERE/chunks.txt}
mkdir -p "$ROOT"
stamp() { echo "$1 $(date +%s) $(date -u +%FT%TZ)" >> "$CHUNKS"; }
if [ ! -d "$ROOT/BASE/correspondences" ] || [ ! -f "$ROOT/BASE/metrics.json" ]; then
  stamp "base start"
  gdna train "$DATA" --stage detail --model "$MODEL" --config "$CONFIG" --out "$ROOT/BASE" --max-steps 3
  stamp "base end"
fi
pids=()
for run in ADV NOADV; do
  mkdir -p "$ROOT/$run"
  [ -d "$ROOT/$run/correspondences" ] || cp -r "$ROOT/BASE/correspondences" "$ROOT/$run/"
  extra=()
  [ "$run" = NOADV ] && extra+=(--no-adversarial)
  [ -f "$ROOT/$run/checkpoint.pt" ] && extra+=(--resume)
  stamp "$run start ${extra[*]:-}"
  OMP_NUM_THREADS=1 gdna train "$DATA" --stage detail --model "$MODEL" --config "$CONFIG" --out "$ROOT/$run" \
    --max-steps "$STEPS" "${extra[@]}" > "$ROOT/$run.out" 2>&1 &
  pids+=($!)
done
for i in 0 1; do
  rc=0; wait "${pids[$i]}" || rc=$?
  stamp "run $i rc $rc"
done
