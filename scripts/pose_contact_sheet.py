"""Render docs/poses.png: the neutral body in one frame of every library pose, front and side.

Run from a checkout:  python scripts/pose_contact_sheet.py [--out docs/poses.png] [--size 256]
Multi-frame poses show their middle frame.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from gdna_cli.body import load_body_model
from gdna_cli.formats.poses import library_names, load_pose
from gdna_cli.render import contact_sheet, fit_frame, render_normal_map, save_png

SIDE_YAW_DEG = 90.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("docs/poses.png"))
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args()
    body = load_body_model()
    faces = body.faces.numpy()
    images, labels = [], []
    with torch.no_grad():
        betas = body.neutral_betas()
        for name in library_names():
            seq = load_pose(name, bone_names=body.bone_names)
            t = seq.num_frames // 2
            verts = body.posed_vertices(betas, torch.from_numpy(seq.rotvec[t : t + 1]),
                                        torch.from_numpy(seq.transl[t : t + 1]))[0].numpy()
            frame = fit_frame(verts, yaws_deg=(0.0, SIDE_YAW_DEG))
            for yaw, view in ((0.0, "front"), (SIDE_YAW_DEG, "side")):
                images.append(render_normal_map(verts, faces, yaw_deg=yaw, size=args.size, frame=frame,
                                                background=(255, 255, 255)))
                labels.append(f"{name} [{t}/{seq.num_frames}] {view}")
    sheet = contact_sheet(images, labels, columns=6)
    save_png(args.out, sheet)
    print(f"wrote {args.out} ({len(labels) // 2} poses)")


if __name__ == "__main__":
    main()
