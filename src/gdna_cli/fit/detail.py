"""Fitting ``z_detail`` to a scan's normals (``gdna fit`` with a model that has a detail network).

The geometry of the fit (z_shape, betas, pose) is fixed by the latent fit (:mod:`gdna_cli.fit.latent`); the
detail network moves no surface, so only its code is left. As in the detail stage's training (the cosine
loss at scan surface points, :mod:`gdna_cli.train.detail`), each scan sample's posed point is taken to its
canonical correspondence under the fitted shape and pose once (:func:`gdna_cli.train.correspondences.correspond`:
the root of largest occupancy, the inverse-transpose of the blended rotation there and the coarse normal),
and the code is optimised with Adam on

    mean(1 - cos(M f(x, z), n_scan)) + weight_prior |eps|^2,   z = mean + (eps * scale) @ basis,

eps the code's coordinates in the detail prior (the PCA Gaussian of the model file), starting at the mean
(eps = 0). Scan normals are oriented like the fit's coarse posed normals first (point clouds have unoriented
normals).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch


@dataclasses.dataclass(frozen=True)
class DetailFitConfig:
    """Settings of the z_detail fit."""

    points: int = 4_000  # ours: scan samples the code is fitted to (as the latent fit's points_per_round)
    steps: int = 100  # ours: Adam steps on eps
    lr: float = 0.05  # ours: Adam step of eps (prior standard deviations)
    weight_prior: float = 1e-3  # ours: as LatentFitConfig.weight_prior (the Mahalanobis term |eps|^2)
    seed: int = 1  # the scan samples' stream (apart from the metrics' samples)


@dataclasses.dataclass
class DetailFit:
    """The fitted code z_detail (Z,); loss_start / loss: the cosine term at the prior mean and at the end;
    points: scan samples with a correspondence; code_sd: sqrt(|eps|^2 / K)."""

    z_detail: np.ndarray
    loss_start: float
    loss: float
    points: int
    code_sd: float

    def metrics(self) -> dict:
        return {"loss_start": round(self.loss_start, 6), "loss": round(self.loss, 6), "points": self.points,
                "code_sd": round(self.code_sd, 3)}


def fit_detail_code(modelfile, body, z_shape: np.ndarray, betas: np.ndarray, rotvec: np.ndarray, transl: np.ndarray,
                    points: np.ndarray, normals: np.ndarray, config: DetailFitConfig = DetailFitConfig()) -> DetailFit:
    """Fit the detail code of a fitted avatar to posed scan samples.

    z_shape (Z,), betas (6,), rotvec (J, 3) with the root, transl (3,): the latent fit (normalised frame);
    points, normals: (N, 3) scan samples and their unit normals in the same frame. The model needs a detail network.
    """
    from gdna_cli.fit.latent import canonical_to_posed, code_from_eps, tensor_prior
    from gdna_cli.model.nets.normals import posed_normals
    from gdna_cli.train.correspondences import PosedSubject, correspond

    model, net = modelfile.model, modelfile.detail.normal_net
    device = model.box_min.device
    prior = tensor_prior(modelfile, device, "z_detail")
    rng = np.random.default_rng(config.seed)
    pick = rng.choice(len(points), min(config.points, len(points)), replace=False)
    x = torch.as_tensor(points[pick], dtype=torch.float32, device=device)
    target = torch.as_tensor(normals[pick], dtype=torch.float32, device=device)
    b = torch.as_tensor(betas, dtype=torch.float32, device=device)[None]
    z = torch.as_tensor(z_shape, dtype=torch.float32, device=device)[None]
    with torch.no_grad():
        joints = body.rest(b.cpu()).joints.to(device)
        transforms = canonical_to_posed(body, joints, torch.as_tensor(rotvec, dtype=torch.float32, device=device)[None],
                                        torch.as_tensor(transl, dtype=torch.float32, device=device)[None])
        volume = model.features(z)
    canonical, valid, matrix, coarse = correspond(model, PosedSubject(transforms, b, z, volume), x)
    canonical, matrix, coarse, target = canonical[valid], matrix[valid], coarse[valid], target[valid]
    with torch.no_grad():
        query = model.canonical_query(canonical[None], b, volume)
        neutral, features = query.neutral[0], query.features[0]
        # orient the scan's normals like the fit's coarse posed normals (point clouds: unoriented)
        sign = torch.sign((posed_normals(coarse, matrix) * target).sum(-1, keepdim=True))
        target = target * torch.where(sign == 0, torch.ones_like(sign), sign)

    def cosine(eps: torch.Tensor) -> torch.Tensor:
        code = code_from_eps(prior, eps)
        n = posed_normals(net(neutral, features, code.expand(len(neutral), -1), coarse), matrix)
        return (1 - (n * target).sum(-1)).mean()

    k = prior["scale"].numel()
    eps = torch.zeros(k, device=device, requires_grad=True)
    if len(neutral) == 0:
        return DetailFit(prior["mean"].cpu().numpy(), float("nan"), float("nan"), 0, 0.0)
    net.requires_grad_(False)
    with torch.no_grad():
        start = float(cosine(eps))
    if k:
        opt = torch.optim.Adam([eps], lr=config.lr)
        for _ in range(config.steps):
            loss = cosine(eps) + config.weight_prior * (eps ** 2).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    with torch.no_grad():
        end = float(cosine(eps))
        code = code_from_eps(prior, eps)
    sd = float(eps.detach().square().mean().sqrt()) if k else 0.0
    return DetailFit(code.cpu().numpy().astype(np.float32), start, end, int(len(neutral)), sd)
