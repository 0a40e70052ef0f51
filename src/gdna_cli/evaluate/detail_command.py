"""The work behind ``gdna eval detail``: normal maps of samples against the real maps of held-out scans.

For every held-out scan k, sample k of the model (latent draws seeded by (seed, k) from the model's priors)
takes the scan's body shape and pose, and is rendered with the implicit renderer in the scan's cached views
(a subset of ``views`` evenly spaced ones): the posed occupancy of the drawn ``z_shape`` is raycast
(:func:`gdna_cli.train.correspondences.compute_correspondences`, near the posed body only) and every hit
gets the normals of each row: "coarse" (the occupancy gradient, skinned) and one row per detail file (its
normal network with a ``z_detail`` drawn from its prior). Every row sees the same pixels. The real maps are
the scans' cached maps at the same resolution, sampled as the predicted maps are (``supersample`` samples per
pixel side, averaged: one ray and the one cached pixel under it by default).

Metrics (:mod:`gdna_cli.evaluate.detail`), per row against the real maps: the spectrum distance and the
two-sample accuracy, both on fully-foreground patches (silhouettes differ between a sample and a held-out
person whatever the normals; the detail stage cannot change them). Writes ``DIR/detail.json`` and
``DIR/contact_sheet.png`` (the first scans' first view: real, then every row).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from gdna_cli.errors import GdnaError
from gdna_cli.evaluate.detail import (
    SpectrumConfig,
    TwoSampleConfig,
    curve_distance,
    foreground_patches,
    spectrum_curve,
    two_sample_accuracy,
)

RESULT_NAME = "detail.json"
SHEET_NAME = "contact_sheet.png"
SHEET_SCANS = 4  # scans shown on the contact sheet
# The reference's proximity for rendering samples: within 0.1 of the posed body (no scan to be near).
BODY_MARGIN = 0.1
BODY_CELL = 0.02
# Patches per set given to the two-sample test (a random subset when there are more).
MAX_PATCHES = 4000


@dataclasses.dataclass
class DetailEvalRequest:
    heldout: Path
    out: Path
    details: list[Path]
    model: Path | None = None  # None: the shipped default model
    seed: int = 0
    views: int = 4
    resolution: int = 128
    patch: int = 8  # ours: 8 px (~12 cm at 128 px): 16 px patches fit only in torsos (26 from 16 held-out maps)
    # Samples per pixel side, the same for both: the predicted maps are raycast at resolution x supersample and
    # block-averaged (train.correspondences.block_average), the real maps take as many of the cached pixels and
    # are averaged so; 1: one ray per pixel and the cached pixel under it.
    supersample: int = 1
    device: str | None = None
    render: bool = True


@dataclasses.dataclass
class MapSet:
    """Normal maps (N, 3, R, R) and masks (N, R, R)."""

    maps: list
    masks: list

    def stacked(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.stack(self.maps), torch.stack(self.masks)


def run_detail_eval(req: DetailEvalRequest, progress: bool = True) -> dict:
    from gdna_cli.body import load_body_model
    from gdna_cli.config import SamplingConfig
    from gdna_cli.data.cache import npz_views
    from gdna_cli.data.dataset import ScanDataset
    from gdna_cli.devices import choose_device
    from gdna_cli.fileio import atomic_output, ensure_output_dir, file_sha256
    from gdna_cli.formats.detailfile import load_detail_file
    from gdna_cli.formats.modelfile import default_model_path, load_model_file
    from gdna_cli.inference import draw_latent, sample_rng
    from gdna_cli.model.nets.normals import posed_normals
    from gdna_cli.progress import progress_bar
    from gdna_cli.train.correspondences import PosedSubject, block_average, compute_correspondences, real_normal_maps
    from gdna_cli.train.detail import encode_map, predicted_map

    dev = choose_device(req.device)
    if req.views < 1:
        raise GdnaError(f"--views {req.views}: must be >= 1")
    if req.supersample < 1:
        raise GdnaError(f"--supersample {req.supersample}: must be >= 1")
    ss = int(req.supersample)
    model_path = req.model or default_model_path()
    if model_path is None:
        raise GdnaError("no --model given and this install ships no default model")
    modelfile = load_model_file(model_path, dev)
    core = modelfile.model
    sha = file_sha256(model_path)
    details = [load_detail_file(p, dev) for p in req.details]
    for path, d in zip(req.details, details):
        if d.coarse_model_sha256 != sha:
            raise GdnaError(f"{path}: was trained on another stage-one model than {model_path}")
    labels = ["coarse"] + [_label(p, d) for p, d in zip(req.details, details)]
    base = details[0].config if details else modelfile.config
    detail_cfg = dataclasses.replace(base.detail, near_margin=BODY_MARGIN, near_cell=BODY_CELL, surface_points=1)
    sampling: SamplingConfig = base.sampling
    if sampling.view_size % (req.resolution * ss):
        raise GdnaError(f"--resolution {req.resolution} x --supersample {ss} must divide the cached maps' "
                        f"{sampling.view_size} px")
    body = load_body_model()
    heldout = ScanDataset(req.heldout, split=None, config=sampling, seed=0, body=body, progress=progress)
    ensure_output_dir(req.out)
    with torch.no_grad():
        rest = body.rest(heldout.betas)
        canonical = body.canonical_transforms(rest.joints)
    transforms = (heldout.bone_transforms @ torch.linalg.inv(canonical)).to(dev)
    real = MapSet([], [])
    rows = {label: MapSet([], []) for label in labels}
    with progress_bar(progress, transient=False) as bar:
        task = bar.add_task("rendering samples", total=heldout.num_scans) if bar is not None else None
        for k, entry in enumerate(heldout.entries):
            arrays = dict(npz_views(heldout.cache_paths[entry.id]))
            pick = np.linspace(0, len(arrays["view_yaws_deg"]), req.views, endpoint=False).astype(int)
            arrays["view_yaws_deg"] = np.asarray(arrays["view_yaws_deg"])[pick]
            rng = sample_rng(req.seed, k)
            z_shape = torch.from_numpy(draw_latent(modelfile.prior()["z_shape"], rng, None))[None].to(dev)
            codes = [torch.from_numpy(draw_latent(d.latent_prior, rng, None)).to(dev) for d in details]
            betas = heldout.betas[k:k + 1].to(dev)
            with torch.no_grad():
                volume = core.features(z_shape)
                near = body.posed_vertices(heldout.betas[k:k + 1], heldout.rotvec[k:k + 1], heldout.transl[k:k + 1])[0]
            subject = PosedSubject(transforms[k:k + 1], betas, z_shape, volume)
            corr = compute_correspondences(core, subject, near.float().to(dev), arrays, detail_cfg, req.seed,
                                           resolution=req.resolution * ss)
            real_maps, real_masks = real_normal_maps(np.asarray(arrays["normal_maps"])[pick], req.resolution, ss)
            offsets = corr.view_offsets
            for v, yaw in enumerate(arrays["view_yaws_deg"]):
                from gdna_cli.render import camera_rotation

                rot = torch.tensor(camera_rotation(float(yaw)), dtype=torch.float32, device=dev)
                sl = slice(int(offsets[v]), int(offsets[v + 1]))
                x, coarse, matrix = corr.pixel_canonical[sl].to(dev), corr.pixel_coarse[sl].to(dev), corr.pixel_matrix[sl].to(dev)
                index = corr.pixel_index[sl].to(dev)
                normals = [posed_normals(coarse, matrix)]
                with torch.no_grad():
                    query = core.canonical_query(x[None], betas, volume)
                    for d, z in zip(details, codes):
                        n = d.normal_net(query.neutral[0], query.features[0], z.expand(len(x), -1), coarse)  # (M, 3)
                        normals.append(posed_normals(n, matrix))
                for label, n in zip(labels, normals):
                    m, mask = predicted_map(n, index, rot, req.resolution * ss)
                    if ss > 1:
                        m, mask = block_average(m.permute(1, 2, 0)[None], mask[None], ss)
                        m, mask = m[0].permute(2, 0, 1), mask[0]
                    rows[label].maps.append(m.cpu())
                    rows[label].masks.append(mask.cpu())
                real.maps.append(real_maps[v].permute(2, 0, 1))
                real.masks.append(real_masks[v])
            if bar is not None:
                bar.advance(task)
    spectrum = SpectrumConfig(patch=req.patch, stride=max(1, req.patch // 2))
    two_sample = TwoSampleConfig(seed=req.seed)
    real_maps, real_masks = real.stacked()
    real_patches = _patches(real_maps, real_masks, spectrum, req.seed)
    real_curve = spectrum_curve(real_maps, real_masks, spectrum)  # once, for every row
    results = []
    for label in labels:
        maps, masks = rows[label].stacked()
        patches = _patches(maps, masks, spectrum, req.seed + 1)
        enough = min(len(patches), len(real_patches)) >= 4
        curve = spectrum_curve(maps, masks, spectrum)
        results.append({
            "model": label,
            "spectrum_distance": curve_distance(curve, real_curve),
            "two_sample_accuracy": two_sample_accuracy(patches, real_patches, two_sample) if enough else float("nan"),
            "patches": len(patches),
            "spectrum_curve": _rounded(curve),
        })
    doc = {"heldout": str(req.heldout), "model": str(model_path), "details": [str(p) for p in req.details],
           "scans": heldout.num_scans, "views": req.views, "resolution": req.resolution, "supersample": ss,
           "patch": req.patch, "seed": req.seed,
           "real_patches": len(real_patches), "real_spectrum_curve": _rounded(real_curve),
           "rows": results}
    with atomic_output(Path(req.out) / RESULT_NAME) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    if req.render:
        from gdna_cli.render import contact_sheet, save_png

        images, names = [], []
        for k in range(min(SHEET_SCANS, heldout.num_scans)):
            i = k * req.views
            images.append(encode_map(real.maps[i] * real.masks[i]))
            names.append(f"{heldout.ids[k]} real")
            for label in labels:
                images.append(encode_map(rows[label].maps[i]))
                names.append(label)
        save_png(Path(req.out) / SHEET_NAME, contact_sheet(images, names, columns=1 + len(labels)))
    return doc


def _rounded(curve: torch.Tensor) -> list[float]:
    """A spectrum curve (log10 power per ring 1 .. patch/2) for the JSON."""
    return [round(float(v), 4) for v in curve]


def _label(path: Path, detail) -> str:
    adversarial = detail.config.detail.adversarial
    return f"{Path(path).parent.name or Path(path).stem} ({'adversarial' if adversarial else 'no adversarial'})"


def _patches(maps: torch.Tensor, masks: torch.Tensor, spectrum: SpectrumConfig, seed: int) -> torch.Tensor:
    patches = foreground_patches(maps, masks, spectrum.patch, spectrum.stride)
    if len(patches) > MAX_PATCHES:
        patches = patches[torch.randperm(len(patches), generator=torch.Generator().manual_seed(seed))[:MAX_PATCHES]]
    return patches


def result_table(doc: dict) -> str:
    lines = [f"{'model':<40} {'spectrum distance':>18} {'two-sample acc %':>17}"]
    for r in doc["rows"]:
        lines.append(f"{r['model']:<40} {r['spectrum_distance']:>18.4f} {100 * r['two_sample_accuracy']:>17.1f}")
    return "\n".join(lines)
