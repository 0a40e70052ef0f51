"""Benchmark `gdna synth`: seconds per subject (canonical mesh + K poses) with 1 and 2 workers.

Usage: python benchmarks/synth.py [--subjects 4] [--poses 2]
Prints a table measured side by side in this run, then one JSON line of the figures.
Target (the training-data issue): at most 20 s per subject with --workers 2 on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

TARGET_SECONDS_PER_SUBJECT = 20.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from gdna_cli.body import load_body_model
    from gdna_cli.data.synth import synthesize

    load_body_model()  # the Anny cache build is a one-off, not part of the per-subject cost
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            start = time.perf_counter()
            synthesize(out, args.subjects, args.poses, seed=args.seed, workers=workers, progress=False)
            rows[workers] = (time.perf_counter() - start) / args.subjects
    print(f"gdna synth, {args.subjects} subjects x {args.poses} poses, seed {args.seed}")
    print(f"{'workers':>8} {'s/subject':>10} {'speed-up':>9} {'target/actual':>14}")
    for w, sec in rows.items():
        print(f"{w:>8} {sec:>10.2f} {rows[1] / sec:>9.2f} {TARGET_SECONDS_PER_SUBJECT / sec:>14.2f}")
    print(json.dumps({"benchmark": "synth", "subjects": args.subjects, "poses_per_subject": args.poses,
                      "seconds_per_subject_workers1": round(rows[1], 3), "seconds_per_subject_workers2": round(rows[2], 3),
                      "speedup": round(rows[1] / rows[2], 3), "target_seconds_per_subject": TARGET_SECONDS_PER_SUBJECT,
                      "meets_target": rows[2] <= TARGET_SECONDS_PER_SUBJECT}))


if __name__ == "__main__":
    main()
