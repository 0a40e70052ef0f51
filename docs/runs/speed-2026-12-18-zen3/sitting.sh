#!/bin/bash
# One sitting of issue 21's benchmarks, before (BEFORE_SRC: `git archive 2e37627 src`) and after (this checkout),
# interleaved. Usage: bash docs/runs/speed-2026-12-18-zen3/sitting.sh BEFORE_SRC OUT DENSE_CACHE
set -u
BEFORE=$1; OUT=$2; CACHE=$3
MODEL=src/gdna_cli/assets/models/default.pt
mkdir -p "$OUT"
stamp() { echo "$(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg) $*" >> "$OUT/times.txt"; }
for i in 1 2 3; do
  stamp deformer_before_$i; PYTHONPATH=$BEFORE python benchmarks/deformer.py --model $MODEL --repeats 3 > "$OUT/deformer_before_$i.txt" 2>&1
  stamp deformer_after_$i; python benchmarks/deformer.py --model $MODEL --repeats 3 > "$OUT/deformer_after_$i.txt" 2>&1
done
for i in 1 2; do
  stamp sample_$i; python benchmarks/sample.py --count 3 --no-bf16-row --model $MODEL --baseline-src "$BEFORE" > "$OUT/sample_$i.txt" 2>&1
done
stamp repose_before; PYTHONPATH=$BEFORE python benchmarks/repose.py > "$OUT/repose_before.txt" 2>&1
stamp repose_after; python benchmarks/repose.py > "$OUT/repose_after.txt" 2>&1
stamp mise_after; python benchmarks/mise.py --model $MODEL --samples 4 --dense-cache "$CACHE" > "$OUT/mise_after.txt" 2>&1
stamp end
