"""Benchmark `gdna synth`: seconds per subject (canonical mesh + K poses) with 1 and 2 workers.

Usage: python benchmarks/synth.py [--subjects 4] [--poses 2] [--seed 0] [--outfits default|legacy]
Prints a table measured side by side in this run, then one JSON line of the figures.

Wall seconds depend on what else the machine runs, so the table also gives CPU seconds per
subject (this process for 1 worker, the worker processes for 2) and the load average.
``--outfits legacy`` draws the garment families and proportions of generator 1 (before issue 17),
so a seed gives the same outfits as then: a like-for-like speed comparison.
Target (issue 17): 128 subjects x 2 poses in 45 minutes with --workers 2, caches included, so
at most about 21 s per subject.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import tempfile
import time
from pathlib import Path

TARGET_SECONDS_PER_SUBJECT = 21.0


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outfits", choices=("default", "legacy"), default="default")
    args = ap.parse_args()
    from gdna_cli.body import load_body_model
    from gdna_cli.data.outfits import LEGACY_PROPORTIONS
    from gdna_cli.data.synth import SynthConfig, synthesize

    config = SynthConfig()
    if args.outfits == "legacy":
        config = dataclasses.replace(config, outfit=LEGACY_PROPORTIONS)
    load_body_model()  # the Anny cache build is a one-off, not part of the per-subject cost
    rows = {}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            start, cpu = time.perf_counter(), cpu_seconds()
            synthesize(out, args.subjects, args.poses, seed=args.seed, workers=workers, config=config, progress=False)
            rows[workers] = ((time.perf_counter() - start) / args.subjects, (cpu_seconds() - cpu) / args.subjects)
    load = max(load, os.getloadavg()[0])
    print(f"gdna synth, {args.subjects} subjects x {args.poses} poses, seed {args.seed}, {args.outfits} outfits, "
          f"load average up to {load:.1f} on {os.cpu_count()} CPUs")
    print(f"{'workers':>8} {'s/subject':>10} {'cpu s/subj':>11} {'speed-up':>9} {'target/actual':>14}")
    for w, (sec, cpu) in rows.items():
        print(f"{w:>8} {sec:>10.2f} {cpu:>11.2f} {rows[1][0] / sec:>9.2f} {TARGET_SECONDS_PER_SUBJECT / sec:>14.2f}")
    print(json.dumps({"benchmark": "synth", "subjects": args.subjects, "poses_per_subject": args.poses, "outfits": args.outfits,
                      "seconds_per_subject_workers1": round(rows[1][0], 3), "seconds_per_subject_workers2": round(rows[2][0], 3),
                      "cpu_seconds_per_subject": round(rows[1][1], 3), "speedup": round(rows[1][0] / rows[2][0], 3),
                      "load_average": round(load, 2), "target_seconds_per_subject": TARGET_SECONDS_PER_SUBJECT,
                      "meets_target": rows[2][0] <= TARGET_SECONDS_PER_SUBJECT}))


if __name__ == "__main__":
    main()
