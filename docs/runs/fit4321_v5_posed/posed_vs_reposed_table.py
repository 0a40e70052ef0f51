# ruff: noqa  (a one-off measurement script, kept as it was run: per scan, fitted.ply (posed) against the reposed avatar and the body; usage: python posed_vs_reposed_table.py DIR)
import json,glob,sys
import numpy as np
rows=[]
for f in sorted(glob.glob(sys.argv[1]+'/s*/metrics.json')):
    d=json.load(open(f)); a=d['fit']; b=d['fit_other_surface']; c=d['body_only']
    mm=lambda m:(round(m['scan_to_fit_mean_m']*1e3,1), round(m['fit_to_scan_mean_m']*1e3,1), round(m['fscore'],3))
    rows.append((mm(a),mm(b),mm(c)))
    print(f.split('/')[-2], 'posed', mm(a), 'reposed', mm(b), 'body', mm(c), 'mesh s', d['seconds']['mesh'], 'total s', d['seconds']['total'], 'poor' if d['poor_fit'] else 'ok')
r=np.array(rows)
for i,n in enumerate(['posed','reposed','body']):
    print(n, 'mean', r[:,i].mean(0).round(2), 'median', np.median(r[:,i],0).round(2))
print('posed better on fit-to-scan', int((r[:,0,1]<r[:,1,1]).sum()), 'of', len(r), '; on scan-to-fit', int((r[:,0,0]<r[:,1,0]).sum()))
