#!/bin/bash
# Run v8 (issue 17): the held-out figures of a finished run, as in docs/runs/v5-long.
# Usage: docs/runs/v8/evaluate.sh DATA RUN EVAL
#   DATA: the training data (docs/runs/v8/run.sh); RUN: the run folder with model.pt; EVAL: folder for the results.
#   Held-out sets, never trained or tuned on (made here when missing):
#     EVAL/../H1234solid  gdna synth --subjects 32 --poses-per-subject 1 --seed 1234 --solid-loose
#     EVAL/../H1234       the same with --hollow-loose (the default before 2026-12-25, as v5-long's held-out set)
set -euo pipefail
DATA=$1
RUN=$2
EVAL=$3
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$EVAL"
ROOT=$(cd "$EVAL/.." && pwd)
stamp() { echo "$1 $(date +%s) $(date -u +%FT%TZ)" >> "$EVAL/times.txt"; }
if [ ! -f "$ROOT/H1234solid/dataset.json" ]; then
  gdna synth --subjects 32 --poses-per-subject 1 --seed 1234 --workers 2 --solid-loose --out "$ROOT/H1234solid"
fi
for prior in pca mixture; do
  stamp "solid-$prior start"
  gdna eval generation "$ROOT/H1234solid" --model "$RUN/model.pt" --count 32 --train-data "$DATA" \
    --prior "$prior" --out "$EVAL/solid-$prior"
  stamp "solid-$prior end"
done
stamp "sample16 start"
gdna sample --count 16 --model "$RUN/model.pt" --out "$EVAL/samples16"
stamp "sample16 end"
python "$HERE/../skirt-freq0/training_codes.py" "$RUN/model.pt" "$EVAL/training-codes-skirts.png"
if [ ! -f "$ROOT/H1234/dataset.json" ]; then
  gdna synth --subjects 32 --poses-per-subject 1 --seed 1234 --workers 2 --hollow-loose --out "$ROOT/H1234"
fi
stamp "hollow-pca start"
gdna eval generation "$ROOT/H1234" --model "$RUN/model.pt" --count 32 --train-data "$DATA" --out "$EVAL/hollow-pca"
stamp "hollow-pca end"
stamp "done"
