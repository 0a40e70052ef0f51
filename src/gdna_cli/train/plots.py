"""Small PNG plots drawn with Pillow (no plotting library needed): the training loss curve."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

PLOT_SIZE = (900, 500)
MARGIN = 60
LEGEND_WIDTH = 170  # a column right of the axes, so that names never cover curves
COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (127, 127, 127)]
# Every logged loss; "latent" is the unweighted mean squared norm of the codes.
CURVES = ("total", "occupancy", "body_skinning", "warp", "joint_skinning", "bone_occupancy", "latent")
LABELS = {"latent": "latent |z|^2"}


def write_loss_plot(log_path: Path, out_path: Path, curves: tuple[str, ...] = CURVES) -> Path | None:
    """Plot the losses of a log.jsonl (the keys in ``curves``) on a log scale against the step; returns the PNG path."""
    from PIL import Image, ImageDraw

    from gdna_cli.render import save_png

    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    if not rows:
        return None
    img = Image.new("RGB", PLOT_SIZE, (255, 255, 255))
    draw = ImageDraw.Draw(img)
    steps = np.array([r["step"] for r in rows], float)
    series = {k: np.array([r.get(k, np.nan) for r in rows], float) for k in curves}
    series = {k: v for k, v in series.items() if np.isfinite(v).any() and (v[np.isfinite(v)] > 0).any()}
    values = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in series.values()])
    lo, hi = math.log10(values.min()), math.log10(values.max())
    hi = hi if hi > lo else lo + 1
    w, h = PLOT_SIZE
    x0, x1, y0, y1 = MARGIN, w - LEGEND_WIDTH, h - MARGIN, MARGIN // 2
    s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)

    def xy(step, value):
        return x0 + (step - s0) / (s1 - s0) * (x1 - x0), y0 - (math.log10(value) - lo) / (hi - lo) * (y0 - y1)

    draw.rectangle([x0, y1, x1, y0], outline=(0, 0, 0))
    for decade in range(math.floor(lo), math.ceil(hi) + 1):
        if lo <= decade <= hi:
            y = xy(s0, 10.0**decade)[1]
            draw.line([x0, y, x1, y], fill=(220, 220, 220))
            draw.text((5, y - 6), f"1e{decade}", fill=(0, 0, 0))
    draw.text((x0, y0 + 10), f"step {int(s0)}", fill=(0, 0, 0))
    draw.text((x1 - 80, y0 + 10), f"step {int(s1)}", fill=(0, 0, 0))
    draw.text((x1 + 12, y0 + 10), "losses, log scale", fill=(0, 0, 0))
    for i, (name, v) in enumerate(series.items()):
        ok = np.isfinite(v) & (v > 0)
        pts = [xy(s, val) for s, val in zip(steps[ok], v[ok])]
        # one colour per curve name, whichever curves a run logs, so plots of two runs compare at a glance
        colour = COLOURS[curves.index(name) % len(COLOURS)]
        if len(pts) > 1:
            draw.line(pts, fill=colour, width=2)
        draw.line([x1 + 12, y1 + 17 + 16 * i, x1 + 32, y1 + 17 + 16 * i], fill=colour, width=2)
        draw.text((x1 + 38, y1 + 10 + 16 * i), LABELS.get(name, name), fill=colour)
    return save_png(out_path, np.asarray(img))
