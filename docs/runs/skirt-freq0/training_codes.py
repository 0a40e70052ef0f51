"""Contact sheet of a model's own training codes (canonical meshes, front and side), for the given scan ids.

Usage: python training_codes.py MODEL OUT.png [--ids s0002_p00,s0003_p00,...] [--resolution 128]
Each cell is the canonical mesh of one training scan's code and betas (MISE at the resolution), rendered as a normal
map from the front and from the side (yaw 90).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gdna_cli.api import inference_config, load_model, render_strip
from gdna_cli.inference import canonical_mesh
from gdna_cli.render import contact_sheet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("out")
    ap.add_argument("--ids", default="s0002_p00,s0003_p00,s0005_p00,s0006_p00,s0008_p00,s0013_p00,s0015_p00,s0020_p00")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--size", type=int, default=320)
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    model = load_model(args.model, device="cpu")
    mf = model.modelfile
    config = inference_config(args.resolution, None, model.device)
    images, labels = [], []
    for scan_id in args.ids.split(","):
        i = mf.train_ids.index(scan_id)
        z = (
            mf.train_latents["z_shape"][i][None].float()
            if isinstance(mf.train_latents["z_shape"], torch.Tensor)
            else torch.from_numpy(np.asarray(mf.train_latents["z_shape"][i]))[None].float()
        )
        betas = mf.train_betas[i][None].float()
        with torch.no_grad():
            mesh = canonical_mesh(mf.model, betas, z, config)
        strip = render_strip(mesh.vertices, mesh.faces, mesh.normals, [0.0, 90.0], args.size)
        images.append(np.concatenate(list(strip), axis=1))
        labels.append(scan_id)
    from PIL import Image

    Image.fromarray(contact_sheet(images, labels, columns=4)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
