"""Per-scan table of a `gdna eval fit --out DIR` folder, with both attempts of fits retried from the prior mean.

Usage: python per_scan.py DIR
"""

import glob
import json
import sys

import numpy as np

root = sys.argv[1]
rows = []
for f in sorted(glob.glob(f"{root}/s*/metrics.json")):
    d = json.load(open(f)); n = f.split('/')[-2]
    r = d['latent'].get('retry')
    first = r['first_fit'] if r else d['fit']
    kept = d['fit']
    rows.append(dict(n=n, s2f=kept['scan_to_fit_mean_m']*1e3, f2s=kept['fit_to_scan_mean_m']*1e3,
                     s2f0=first['scan_to_fit_mean_m']*1e3, f2s0=first['fit_to_scan_mean_m']*1e3,
                     bs=d['body_only']['scan_to_fit_mean_m']*1e3, bf=d['body_only']['fit_to_scan_mean_m']*1e3,
                     sec=d['seconds']['total'], poor=d['poor_fit'], start=d['latent']['start'], sd=d['latent']['code_sd'],
                     retry=(r['kept'], r['first_start'], len(r['first_poor_fit_reasons']), len(r['poor_fit_reasons'])) if r else None))
print("# scan, kept: scan-to-fit fit-to-scan mm | first attempt | body-only | seconds | poor | code sd | start | retry (kept, first start)")
for r in rows:
    print(f"{r['n']} {r['s2f']:.1f} {r['f2s']:.1f} | {r['s2f0']:.1f} {r['f2s0']:.1f} | {r['bs']:.1f} {r['bf']:.1f} | {r['sec']:.1f} | {'poor' if r['poor'] else 'ok'} | {r['sd']:.2f} | {r['start']} | {r['retry']}")
k = lambda key: np.array([r[key] for r in rows])
for label, a, b in (("with the retry (kept)", k('s2f'), k('f2s')), ("first attempt only", k('s2f0'), k('f2s0')), ("body only", k('bs'), k('bf'))):
    print(f"{label:24s} scan-to-fit mean {a.mean():.1f} median {np.median(a):.1f}; fit-to-scan mean {b.mean():.1f} median {np.median(b):.1f}")
print(f"full better than body-only on both: kept {int(((k('s2f') < k('bs')) & (k('f2s') < k('bf'))).sum())}, first {int(((k('s2f0') < k('bs')) & (k('f2s0') < k('bf'))).sum())} of {len(rows)}")
print(f"retried {sum(r['retry'] is not None for r in rows)}, kept the retry {sum(r['retry'] is not None and r['retry'][0] == 'again' for r in rows)}; poor after: {int(k('poor').sum())}")
print(f"seconds per scan mean {k('sec').mean():.1f} (min {k('sec').min():.1f}, max {k('sec').max():.1f})")
