# ruff: noqa  (a one-off measurement script, kept as it was run: per scan, this run's fit against an earlier run's of the same scans and the body; usage: python within_table.py DIR [EARLIER_DIR])
import json, glob, os, sys
import numpy as np
rows = []
mm = lambda m: (round(m['scan_to_fit_mean_m'] * 1e3, 1), round(m['fit_to_scan_mean_m'] * 1e3, 1), round(m['fscore'], 3))
for f in sorted(glob.glob(sys.argv[1] + '/s*/metrics.json')):
    d = json.load(open(f)); sid = f.split('/')[-2]
    earlier = os.path.join(sys.argv[2], sid, 'metrics.json') if len(sys.argv) > 2 else None
    e = json.load(open(earlier)) if earlier and os.path.exists(earlier) else d  # no earlier run: 'before' = now
    a, b, c = mm(d['fit']), mm(e['fit']), mm(d['body_only'])
    rows.append((a, b, c))
    lat = d['latent']
    print(sid, 'now', a, 'before', b, 'body', c, 'betas moved' if lat['betas_moved_within'] else 'betas kept',
          'code sd', lat['code_sd'], 'total s', d['seconds']['total'], 'poor' if d['poor_fit'] else 'ok')
r = np.array(rows)
for i, n in enumerate(['now', 'before', 'body']):
    print(n, 'mean', r[:, i].mean(0).round(2), 'median', np.median(r[:, i], 0).round(2))
print('now better than the body on both', int(((r[:, 0, 0] < r[:, 2, 0]) & (r[:, 0, 1] < r[:, 2, 1])).sum()), 'of', len(r))
print('before better than the body on both', int(((r[:, 1, 0] < r[:, 2, 0]) & (r[:, 1, 1] < r[:, 2, 1])).sum()), 'of', len(r))
