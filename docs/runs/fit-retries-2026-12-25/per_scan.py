# ruff: noqa  (a one-off measurement script, kept as it was run)
"""Per-scan table of a `gdna eval fit --out DIR` folder: the kept fit, the fit before the retry on the registered
body (LatentFitConfig.retry_on_registered_body; latent.retry_body_kept, or latent.retry_global_kept of the first
try with the global transform alone kept) and that retry, the body alone.

Usage: python per_scan.py DIR
"""

import glob
import json
import sys

import numpy as np


def row(path: str) -> dict:
    d = json.load(open(path))
    held = d["latent"].get("retry_body_kept") or d["latent"].get("retry_global_kept")
    before = held["before_fit"] if held else d["fit"]
    mm = lambda fit, key: fit[key] * 1e3  # noqa: E731
    return dict(
        n=path.split("/")[-2], s2f=mm(d["fit"], "scan_to_fit_mean_m"), f2s=mm(d["fit"], "fit_to_scan_mean_m"),
        s2f0=mm(before, "scan_to_fit_mean_m"), f2s0=mm(before, "fit_to_scan_mean_m"),
        bs=mm(d["body_only"], "scan_to_fit_mean_m"), bf=mm(d["body_only"], "fit_to_scan_mean_m"),
        f1=d["fit"]["fscore"], sec=d["seconds"]["total"], poor=d["poor_fit"], start=d["latent"]["start"],
        mean_retry=(d["latent"].get("retry") or {}).get("kept"),
        held=None if not held else ("kept" if held["kept"] else "dropped", round(mm(held["fit"], "scan_to_fit_mean_m"), 1),
                                    round(mm(held["fit"], "fit_to_scan_mean_m"), 1)))


def main() -> None:
    rows = [row(f) for f in sorted(glob.glob(f"{sys.argv[1]}/s*/metrics.json"))]
    print("# scan, kept: scan-to-fit fit-to-scan mm | before the retry on the body | body-only | F1cm | seconds | poor"
          " | start | mean retry kept | retry on the body (kept?, its scan-to-fit, fit-to-scan)")
    for r in rows:
        print(f"{r['n']} {r['s2f']:.1f} {r['f2s']:.1f} | {r['s2f0']:.1f} {r['f2s0']:.1f} | {r['bs']:.1f} {r['bf']:.1f}"
              f" | {r['f1']:.3f} | {r['sec']:.1f} | {'poor' if r['poor'] else 'ok'} | {r['start']} | {r['mean_retry']}"
              f" | {r['held']}")
    k = lambda key: np.array([r[key] for r in rows])  # noqa: E731
    for label, a, b in (("kept", k("s2f"), k("f2s")), ("before the retry on the body", k("s2f0"), k("f2s0")),
                        ("body only", k("bs"), k("bf"))):
        print(f"{label:29s} scan-to-fit mean {a.mean():.1f} median {np.median(a):.1f}; "
              f"fit-to-scan mean {b.mean():.1f} median {np.median(b):.1f}")
    better = int(((k("s2f") < k("bs")) & (k("f2s") < k("bf"))).sum())
    print(f"full better than body-only on both: {better} of {len(rows)}; F-score mean {k('f1').mean():.3f}")
    held = [r for r in rows if r["held"] is not None]
    print(f"retries on the body {len(held)}, kept {sum(r['held'][0] == 'kept' for r in held)}; "
          f"poor after: {int(k('poor').sum())}")
    print(f"seconds per scan mean {k('sec').mean():.1f} (min {k('sec').min():.1f}, max {k('sec').max():.1f})")


if __name__ == "__main__":
    main()
