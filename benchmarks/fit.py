"""Benchmark the full fit (`gdna fit` without --body-only) against --body-only, as `gdna eval fit` runs it.

Usage: python benchmarks/fit.py DATA [--model M] [--limit N] [--out DIR] [--threads T] [--set FIELD=VALUE ...]
DATA is a `gdna synth` folder the model never saw (the issue's held-out set: `gdna synth --subjects 10
--poses-per-subject 2 --seed 4321 --out DATA`). Every scan is fitted as `gdna eval fit` fits it; with
--out the fits are kept in DIR/<id>/ and a re-run only fits the missing ones (the seconds of kept
scans are those they were fitted in). `--set` overrides a field of LatentFitConfig (`--set rounds=8`).
Prints one row per scan (distances in mm, seconds per stage), the summary table, then one JSON line.
Targets (issue 18): mean scan-to-fit and fit-to-scan distance at most 8 mm each, better than
--body-only on both, at most 90 s per scan on the 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

TARGET_MM = 8.0
TARGET_SECONDS = 90.0


def parse_sets(items: list[str]):
    from gdna_cli.fit.latent import LatentFitConfig

    config = LatentFitConfig()
    for item in items:
        name, _, value = item.partition("=")
        current = getattr(config, name, None)
        if current is None or isinstance(current, tuple):
            sys.exit(f"--set {item}: not a number or flag field of LatentFitConfig")
        parsed = value.lower() in ("1", "true", "yes") if isinstance(current, bool) else type(current)(value)
        config = dataclasses.replace(config, **{name: parsed})
        print(f"LatentFitConfig.{name} = {parsed}")
    return config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--model", type=Path, default=None, help="model file (default: the shipped model)")
    ap.add_argument("--limit", type=int, default=None, help="the first N scans only")
    ap.add_argument("--out", type=Path, default=None, help="keep the fits here (resumable)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads of the latent fit (default: torch's)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    config = parse_sets(args.set)
    from rich.console import Console

    from gdna_cli.api import load_model
    from gdna_cli.body import load_body_model
    from gdna_cli.evaluate.fit_command import result_table, summarise
    from gdna_cli.fit.full import fit_folder

    load_body_model()  # built once per process, not part of the per-scan time
    model = load_model(args.model)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch)
        print(f"{'scan':<12} {'s2f':>6} {'f2s':>6} {'body s2f':>9} {'body f2s':>9} {'F@1cm':>6} "
              f"{'register':>9} {'latent':>7} {'mesh':>6} {'total':>7} {'cpu':>6}  poor")

        def row(name: str, m: dict) -> None:
            f, b, s = m["fit"], m["body_only"], m["seconds"]
            print(f"{name:<12} {f['scan_to_fit_mean_m'] * 1e3:6.1f} {f['fit_to_scan_mean_m'] * 1e3:6.1f} "
                  f"{b['scan_to_fit_mean_m'] * 1e3:9.1f} {b['fit_to_scan_mean_m'] * 1e3:9.1f} {f['fscore']:6.2f} "
                  f"{s['register']:9.1f} {s['latent']:7.1f} {s['mesh']:6.1f} {s['total']:7.1f} "
                  f"{m.get('cpu_seconds', {}).get('total', float('nan')):6.1f}  "
                  f"{'; '.join(m['poor_fit_reasons'])}", flush=True)

        counts = fit_folder(args.data, out, model.modelfile, model.model_id, config=config, overlay=args.out is not None,
                            show_progress=False, limit=args.limit, on_done=row)
    per_scan = counts["metrics"]
    if not per_scan:
        sys.exit("no scan was fitted")
    summary = summarise(per_scan)
    doc = {"data": str(args.data), "scans": len(per_scan), "poor_fits": sorted(k for k, d in per_scan.items()
                                                                             if d["poor_fit"]),
           "summary": summary}
    Console().print(result_table({**doc, "model": model.model_id}))
    f, b = summary["fit"], summary["body_only"]
    result = {
        "scans": len(per_scan),
        "scan_to_fit_mean_mm": round(f["scan_to_fit_mean_m"]["mean"] * 1e3, 2),
        "fit_to_scan_mean_mm": round(f["fit_to_scan_mean_m"]["mean"] * 1e3, 2),
        "body_scan_to_fit_mean_mm": round(b["scan_to_fit_mean_m"]["mean"] * 1e3, 2),
        "body_fit_to_scan_mean_mm": round(b["fit_to_scan_mean_m"]["mean"] * 1e3, 2),
        "scan_to_fit_median_mm": round(f["scan_to_fit_mean_m"]["median"] * 1e3, 2),
        "fit_to_scan_median_mm": round(f["fit_to_scan_mean_m"]["median"] * 1e3, 2),
        "fscore_mean": f["fscore"]["mean"],
        "body_fscore_mean": b["fscore"]["mean"],
        "normal_consistency_mean": f["normal_consistency"]["mean"],
        "seconds_per_scan_mean": summary["seconds"]["total"]["mean"],
        "seconds_per_scan_max": summary["seconds"]["total"]["max"],
        # CPU seconds of the process (all threads): an idle machine's wall seconds at one thread
        "cpu_seconds_per_scan_mean": summary.get("cpu_seconds", {}).get("total", {}).get("mean"),
        "poor_fits": len(doc["poor_fits"]),
        "wall_seconds": round(time.perf_counter() - start, 1),
    }
    result["meets_distance_target"] = (result["scan_to_fit_mean_mm"] <= TARGET_MM
                                       and result["fit_to_scan_mean_mm"] <= TARGET_MM)
    result["better_than_body_only"] = (result["scan_to_fit_mean_mm"] < result["body_scan_to_fit_mean_mm"]
                                       and result["fit_to_scan_mean_mm"] < result["body_fit_to_scan_mean_mm"])
    result["meets_time_target"] = result["seconds_per_scan_mean"] <= TARGET_SECONDS
    print(json.dumps(result))


if __name__ == "__main__":
    main()
