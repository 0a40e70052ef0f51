"""Per-scan table of a `gdna eval fit --out DIR` folder, with both attempts of fits retried from the prior mean.

Usage: python per_scan.py DIR
"""

import glob
import json
import sys

import numpy as np


def row(path: str) -> dict:
    d = json.load(open(path))
    retry = d["latent"].get("retry")
    first, kept = (retry["first_fit"] if retry else d["fit"]), d["fit"]
    mm = lambda fit, key: fit[key] * 1e3  # noqa: E731
    return dict(
        n=path.split("/")[-2], s2f=mm(kept, "scan_to_fit_mean_m"), f2s=mm(kept, "fit_to_scan_mean_m"),
        s2f0=mm(first, "scan_to_fit_mean_m"), f2s0=mm(first, "fit_to_scan_mean_m"),
        bs=mm(d["body_only"], "scan_to_fit_mean_m"), bf=mm(d["body_only"], "fit_to_scan_mean_m"),
        sec=d["seconds"]["total"], poor=d["poor_fit"], start=d["latent"]["start"], sd=d["latent"]["code_sd"],
        retry=(retry["kept"], retry["first_start"], len(retry["first_poor_fit_reasons"]), len(retry["poor_fit_reasons"]))
        if retry else None)


def main() -> None:
    rows = [row(f) for f in sorted(glob.glob(f"{sys.argv[1]}/s*/metrics.json"))]
    print("# scan, kept: scan-to-fit fit-to-scan mm | first attempt | body-only | seconds | poor | code sd | start"
          " | retry (kept, first start, reasons first, reasons kept)")
    for r in rows:
        print(f"{r['n']} {r['s2f']:.1f} {r['f2s']:.1f} | {r['s2f0']:.1f} {r['f2s0']:.1f} | {r['bs']:.1f} {r['bf']:.1f}"
              f" | {r['sec']:.1f} | {'poor' if r['poor'] else 'ok'} | {r['sd']:.2f} | {r['start']} | {r['retry']}")
    k = lambda key: np.array([r[key] for r in rows])  # noqa: E731
    for label, a, b in (("with the retry (kept)", k("s2f"), k("f2s")), ("first attempt only", k("s2f0"), k("f2s0")),
                        ("body only", k("bs"), k("bf"))):
        print(f"{label:24s} scan-to-fit mean {a.mean():.1f} median {np.median(a):.1f}; "
              f"fit-to-scan mean {b.mean():.1f} median {np.median(b):.1f}")
    kept_better = int(((k("s2f") < k("bs")) & (k("f2s") < k("bf"))).sum())
    first_better = int(((k("s2f0") < k("bs")) & (k("f2s0") < k("bf"))).sum())
    print(f"full better than body-only on both: kept {kept_better}, first {first_better} of {len(rows)}")
    retried = [r for r in rows if r["retry"] is not None]
    print(f"retried {len(retried)}, kept the retry {sum(r['retry'][0] == 'again' for r in retried)}; "
          f"poor after: {int(k('poor').sum())}")
    print(f"seconds per scan mean {k('sec').mean():.1f} (min {k('sec').min():.1f}, max {k('sec').max():.1f})")


if __name__ == "__main__":
    main()
