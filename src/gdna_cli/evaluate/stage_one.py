"""Stage one's metrics on the training scans: posed occupancy IoU and skinning error against GT weights.

``core`` is a stage-one model (gdna_cli.model.fields.GDNAModel) and ``dataset`` the training
ScanDataset it was trained on: scan i has shape code i, betas ``dataset.betas[i]`` and bone
transforms ``dataset.bone_transforms[i]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gdna_cli.config import Config
from gdna_cli.model.targets import BodyTargets

EVAL_CHUNK = 4096  # posed points per evaluation call


def posed_iou(core, dataset, targets: BodyTargets, config: Config, seed: int) -> float:
    """IoU of posed occupancy on the training scans at fresh (held-out) query points, averaged over the scans."""
    from gdna_cli.data.scans import load_scan_mesh

    ious = []
    for i, entry in enumerate(dataset.entries):
        verts, faces = load_scan_mesh(entry.mesh_path)
        # the generator [seed, 7919, i] is distinct from every training draw
        pts, gt = held_out_points(verts, faces, config, np.random.default_rng([seed, 7919, i]))
        pred = posed_inside(core, dataset, targets, i, pts)
        ious.append((pred & gt).sum() / max((pred | gt).sum(), 1))
    return float(np.mean(ious))


def held_out_points(verts: np.ndarray, faces: np.ndarray, config: Config, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``train.eval_points`` points, half near the scan surface (with the sampling noise), half uniform in its padded box.

    verts: (V, 3); faces: (F, 3) -> points (P, 3) and whether each is inside the scan (P,).
    """
    from gdna_cli.geometry import inside, sample_surface

    n = config.train.eval_points
    near, _, _ = sample_surface(verts, faces, n // 2, rng)
    near = near + rng.normal(0.0, config.sampling.near_sigma, near.shape)
    lo, hi = verts.min(0) - config.sampling.uniform_padding, verts.max(0) + config.sampling.uniform_padding
    pts = np.concatenate([near, rng.uniform(lo, hi, (n - n // 2, 3))])
    return pts, inside(verts, faces, pts)


def posed_inside(core, dataset, targets: BodyTargets, i: int, pts: np.ndarray) -> np.ndarray:
    """Whether the model puts each posed point of scan i inside, ``EVAL_CHUNK`` points at a time. pts: (P, 3) -> (P,) bool."""
    index = torch.tensor([i])
    betas = dataset.betas[index]
    transforms = dataset.bone_transforms[index] @ torch.linalg.inv(targets.canonical[index])  # canonical -> posed
    with torch.no_grad():
        z = core.z_shape(index)
        volume = core.features(z)
        pred = []
        for s in range(0, len(pts), EVAL_CHUNK):
            x = torch.from_numpy(pts[s : s + EVAL_CHUNK]).float()[None]
            pred.append(core.posed_occupancy(x, transforms, betas, z, volume, with_gradients=False).logits[0] > 0)
    return torch.cat(pred).numpy()


def skinning_l1(core, dataset, data_dir: Path, max_vertices: int = 20000) -> float | None:
    """Mean L1 between learned and GT weights on the GT canonical surface (synthetic sets only; None without GT).

    Up to ``max_vertices`` GT canonical vertices per scan, the L1 summed over the bones, averaged over vertices and scans.
    """
    errors = []
    for i, entry in enumerate(dataset.entries):
        gt_path = data_dir / "gt" / f"{entry.id}.npz"
        if not gt_path.exists():
            continue
        verts, dense = gt_canonical_weights(gt_path, core.skinning.mlp.out.out_features, max_vertices,
                                            np.random.default_rng(i))
        with torch.no_grad():
            w = core.skinning_weights(torch.from_numpy(verts)[None], dataset.betas[i : i + 1], core.z_shape(torch.tensor([i])))[0]
        errors.append(float((w - torch.from_numpy(dense)).abs().sum(-1).mean()))
    return float(np.mean(errors)) if errors else None


def gt_canonical_weights(gt_path: Path, bones: int, max_vertices: int, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
    """A random subset of a scan's GT canonical vertices with their dense GT weights.

    The file holds canonical_vertices (V, 3) and sparse weights weight_index / weight_value (V, K).
    Returns vertices (M, 3) and weights (M, bones), M = min(max_vertices, V).
    """
    with np.load(gt_path, allow_pickle=False) as gt:
        verts = gt["canonical_vertices"]
        idx, val = gt["weight_index"].astype(np.int64), gt["weight_value"]
    pick = rng.choice(len(verts), size=min(max_vertices, len(verts)), replace=False)
    dense = np.zeros((len(pick), bones), np.float32)
    np.put_along_axis(dense, idx[pick], val[pick], 1)
    return verts[pick], dense
