#!/bin/bash
# Issue 19 figures for docs/runs/detail-v5p: both held-out sets with the four detail files (this run's and
# detail-v5's 3000-step ones) in one evaluation each (the same samples and pixels for every row), side by side on
# one thread each; then the 8-sample sheet and the same-shape picture of this run's adversarial model.
# Usage: docs/runs/detail-v5p/evaluate.sh ROOT OUT [H4321 H5151]
#   ROOT: this run's ADV and NOADV; OUT: the evaluations; the held-out sets (README) default to this session's folders
set -euo pipefail
ROOT=$1
OUT=$2
HERE=$(cd "$(dirname "$0")" && pwd)
OLD="$HERE/../detail-v5/steps3000"
mkdir -p "$OUT"
details=(--detail "$ROOT/NOADV/detail.pt" --detail "$ROOT/ADV/detail.pt"
         --detail "$OLD/noadv.detail.pt" --detail "$OLD/adv.detail.pt")
pids=()
for held in "${3:-/work/dev/H4321solid}" "${4:-/work/dev/H5151solid}"; do
  name=$(basename "$held")
  OMP_NUM_THREADS=1 gdna eval detail "$held" "${details[@]}" --views 4 --seed 0 --out "$OUT/$name" \
    > "$OUT/$name.out" 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
gdna sample --model "$ROOT/ADV/model.pt" --count 8 --resolution 128 --out "$OUT/samples8"
gdna sample --model "$ROOT/ADV/model.pt" --count 4 --resolution 128 --same-shape --out "$OUT/same4"
python "$HERE/../detail1500/same_shape_angle.py" "$OUT/same4" > "$OUT/same4.json"
