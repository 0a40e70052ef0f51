"""Model files without a training run, for tests and benchmarks: the real network, fitted briefly to bodies.

:func:`fit_body_model` fits a :class:`gdna_cli.model.fields.GDNAModel`'s canonical occupancy (generator
and occupancy net, one auto-decoder code per subject) to the inside/outside of S canonical Anny
bodies and its skinning field to the body's weights around them. The result is body-like but
naked and coarse: it exercises inference exactly as a trained model does (same architecture,
same model file), not the quality of training. Never a substitute for ``gdna train``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.config import CPU_SMALL, Config


@dataclasses.dataclass(frozen=True)
class BodyFit:
    steps: int = 200  # Adam steps over occupancy, generator and codes
    skinning_steps: int = 100  # Adam steps over the skinning field
    points: int = 4096  # points per step per subject
    lr: float = 3e-3
    pool: int = 60_000  # labelled points per subject, drawn once
    near_sigma: tuple[float, ...] = (0.01, 0.04)  # Gaussian offsets around surface samples (m)
    uniform_fraction: float = 0.2  # share of the pool drawn uniformly in the box
    code_init_std: float = 0.1  # codes start off zero so the AdaIN styles get gradients
    seed: int = 0


# A tiny architecture for fast tests: every part of cpu-small, a few times narrower.
TINY = Config(name="dev-tiny", model=dataclasses.replace(
    CPU_SMALL.model, generator_channels=(16, 8, 8, 8), generator_base=(8, 2, 8), encoding_frequencies=4, occupancy_width=48,
    occupancy_depth=3, skinning_width=32, skinning_depth=2, warp_width=16, warp_depth=2, skinning_grid=(16, 4, 16),
    shared_grid_channels=0),
    train=CPU_SMALL.train)  # volume, encoding and shared grid (none) pinned: the tests tuned on them must not follow cpu-small


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    from gdna_cli.geometry import barycentric

    return barycentric(p, a, b, c)


def labelled_pool(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, box: tuple[np.ndarray, np.ndarray],
                  fit: BodyFit, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points around and inside one body with occupancy labels and the body's weights at the closest point.

    vertices: (V, 3); faces: (F, 3); weights: (V, J) -> points (P, 3), labels (P,) in {0, 1}, weights (P, J).
    """
    from gdna_cli.geometry import inside, signed_distance

    n_uniform = int(fit.pool * fit.uniform_fraction)
    n_near = fit.pool - n_uniform
    pick = rng.integers(0, len(vertices), n_near)
    sigma = np.asarray(fit.near_sigma)[rng.integers(0, len(fit.near_sigma), n_near)]
    near = vertices[pick] + rng.standard_normal((n_near, 3)) * sigma[:, None]
    uniform = rng.uniform(box[0], box[1], (n_uniform, 3))
    pts = np.concatenate([near, uniform])
    labels = inside(vertices, faces, pts).astype(np.float32)
    _, face, closest = signed_distance(vertices, faces, pts)
    tri = faces[face]
    bary = _barycentric(closest, vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]])
    w = (weights[tri] * bary[..., None]).sum(1)
    return pts.astype(np.float32), labels, w.astype(np.float32)


def fit_body_model(body, betas: torch.Tensor, config: Config = TINY, fit: BodyFit = BodyFit()):
    """A GDNAModel fitted to the canonical bodies of betas (S, 6); one latent code per subject. Returns the model (eval)."""
    from gdna_cli.model.fields import GDNAModel

    torch.manual_seed(fit.seed)
    rng = np.random.default_rng(fit.seed)
    s = len(betas)
    model = GDNAModel(config.model, body.num_bones, betas.shape[1], s, body.bone_names)
    with torch.no_grad():
        model.z_shape.weight.normal_(0.0, fit.code_init_std)
        model.z_detail.weight.normal_(0.0, fit.code_init_std)
        verts = body.canonical_vertices(betas).double().numpy()
    box = (model.box_min.numpy(), model.box_max.numpy())
    faces, weights = body.faces.numpy(), body.skinning_weights.double().numpy()
    pools = [labelled_pool(verts[i], faces, weights, box, fit, rng) for i in range(s)]
    pts = torch.from_numpy(np.stack([p[0] for p in pools]))
    lab = torch.from_numpy(np.stack([p[1] for p in pools]))
    wts = torch.from_numpy(np.stack([p[2] for p in pools]))
    gen = torch.Generator().manual_seed(fit.seed)
    occ_params = [*model.generator.parameters(), *model.occupancy.parameters(), model.z_shape.weight]
    if model.shared_grid is not None:
        occ_params.append(model.shared_grid)
    opt = torch.optim.Adam(occ_params, lr=fit.lr)
    subjects = torch.arange(s)
    for _ in range(fit.steps):
        pick = torch.randint(pts.shape[1], (s, fit.points), generator=gen)
        x = torch.gather(pts, 1, pick[..., None].expand(-1, -1, 3))
        y = torch.gather(lab, 1, pick)
        logits, _ = model.occupancy_logits(x, betas, model.features(model.z_shape(subjects)))
        loss = F.binary_cross_entropy_with_logits(logits, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    opt = torch.optim.Adam(model.skinning.parameters(), lr=fit.lr)
    for _ in range(fit.skinning_steps):
        pick = torch.randint(pts.shape[1], (s, fit.points), generator=gen)
        x = torch.gather(pts, 1, pick[..., None].expand(-1, -1, 3))
        w = model.skinning_weights(x, betas, model.z_shape(subjects).detach())
        loss = F.mse_loss(w, torch.gather(wts, 1, pick[..., None].expand(-1, -1, wts.shape[-1])))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return model.eval()


def write_body_model(path: Path | str, body, betas: torch.Tensor, config: Config = TINY, fit: BodyFit = BodyFit()) -> Path:
    """Fit (:func:`fit_body_model`) and write a model file that ``gdna sample`` reads."""
    from gdna_cli.formats.modelfile import write_model_file

    model = fit_body_model(body, betas, config, fit)
    write_model_file(Path(path), model, config, body.bone_names, betas, [f"body-{i}" for i in range(len(betas))])
    return Path(path)


@dataclasses.dataclass(frozen=True)
class RandomDetail:
    """A detail network without training (tests): residual mode, its last layer drawn at random."""

    width: int = 32  # the normal network's hidden width and depth (tiny)
    depth: int = 3
    frequencies: int = 4
    offset_std: float = 0.5  # std of the last layer's weights times sqrt(width): offsets of about this to the coarse normal
    code_std: float = 4.0  # std of the random detail codes (large: the normals differ visibly between codes)
    seed: int = 0


def write_random_detail(model_path: Path | str, path: Path | str, detail: RandomDetail = RandomDetail()) -> Path:
    """A detail file (formats.detailfile) for a model file, as ``gdna train --stage detail`` writes one, but with a
    random normal network and random codes: it exercises the plumbing of detail (merge, sampling, outputs), not the
    quality of training. Never a substitute for ``gdna train --stage detail``."""
    from gdna_cli.config import DetailConfig
    from gdna_cli.fileio import file_sha256
    from gdna_cli.formats.detailfile import write_detail_file
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.model.nets.normals import make_normal_net

    modelfile = load_model_file(model_path)
    config = dataclasses.replace(modelfile.config, detail=DetailConfig(
        normal_width=detail.width, normal_depth=detail.depth, normal_skip=None,
        normal_encoding_frequencies=detail.frequencies, normal_activation="relu", normal_weight_norm=False,
        normal_mode="residual"))
    torch.manual_seed(detail.seed)
    net = make_normal_net(config.model, config.detail)
    with torch.no_grad():
        net.mlp.out.weight.normal_(0.0, detail.offset_std / detail.width ** 0.5)
    codes = torch.randn(len(modelfile.train_ids), config.model.z_detail_dim) * detail.code_std
    write_detail_file(Path(path), net, codes, config, file_sha256(model_path), modelfile.train_ids)
    return Path(path)
