"""Render docs/synth.png: normal maps of random scans of a synthetic dataset.

Run from a checkout:  python scripts/synth_contact_sheet.py DATA [--count 12] [--out docs/synth.png] [--seed 0]
                      [--one-per-subject]
docs/synth.png: gdna synth --subjects 16 --poses-per-subject 2 --seed 0 --out DATA, then
                python scripts/synth_contact_sheet.py DATA --count 16 --one-per-subject
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

from gdna_cli.render import contact_sheet, render_normal_map, save_png


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("data", type=Path)
    ap.add_argument("--count", type=int, default=12)
    ap.add_argument("--out", type=Path, default=Path("docs/synth.png"))
    ap.add_argument("--size", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--one-per-subject", action="store_true", help="show one random pose of each of the first --count subjects")
    args = ap.parse_args()
    doc = json.loads((args.data / "dataset.json").read_text())
    ids = doc["ids"]
    rng = np.random.default_rng(args.seed)
    if args.one_per_subject:
        by_subject: dict[str, list[int]] = {}
        for i, sid in enumerate(ids):
            by_subject.setdefault(doc["subjects"][sid], []).append(i)
        pick = [int(rng.choice(v)) for _, v in sorted(by_subject.items())[: args.count]]
    else:
        pick = sorted(rng.choice(len(ids), size=min(args.count, len(ids)), replace=False))
    images, labels = [], []
    for i in pick:
        sid = ids[i]
        mesh = trimesh.load(args.data / "scans" / f"{sid}.ply", process=False)
        info = doc["subject_info"][doc["subjects"][sid]]
        images.append(render_normal_map(mesh.vertices, mesh.faces, size=args.size, background=(255, 255, 255)))
        garments = [g for g in info["outfit"] if g != "shoes"]
        if "hair-short" in garments and {"hair-long", "hair-ponytail"} & set(garments):
            garments.remove("hair-short")  # the cap under longer hair
        outfit = ", ".join(garments)
        labels.append(f"{sid}: {outfit}; {info['poses'][int(sid[-2:])]}")
    save_png(args.out, contact_sheet(images, labels, columns=4))
    print(f"wrote {args.out} ({len(images)} scans)")


if __name__ == "__main__":
    main()
